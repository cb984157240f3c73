// Stand-in for the core's Servo library (3.1.2): pulses in microseconds, clamped to the
// attach() range; attach(pin, min, max, value) starts at `value` instead of 1500 us.
#pragma once

#include "Arduino.h"

#define DEFAULT_NEUTRAL_PULSE_WIDTH 1500

class Servo {
 public:
  uint8_t attach(int pin, uint16_t min_us, uint16_t max_us) {
    return attach(pin, min_us, max_us, DEFAULT_NEUTRAL_PULSE_WIDTH);
  }
  uint8_t attach(int pin, uint16_t min_us, uint16_t max_us, int value);
  void detach();
  void writeMicroseconds(int us);
  int readMicroseconds() const { return us_; }
  bool attached() const { return attached_; }
  // Host build: every pulse width the servo was sent, first the one at attach().
  static const int* history(size_t* n);

 private:
  bool attached_ = false;
  int pin_ = -1;
  uint16_t min_ = 544, max_ = 2400;
  int us_ = 0;
};
