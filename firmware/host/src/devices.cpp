// Servo and OTA stand-ins: the servo remembers every pulse it was sent (so tests see a snap at
// attach), OTA is configured and never updates.
#include <vector>

#include "ArduinoOTA.h"
#include "Servo.h"

namespace {
std::vector<int> g_pulses;
}

uint8_t Servo::attach(int pin, uint16_t min_us, uint16_t max_us, int value) {
  pin_ = pin;
  min_ = min_us;
  max_ = max_us;
  attached_ = true;
  pinMode(static_cast<uint8_t>(pin), OUTPUT);
  writeMicroseconds(value);
  return 1;
}

void Servo::writeMicroseconds(int us) {
  if (us < min_) us = min_;
  if (us > max_) us = max_;
  us_ = us;
  if (attached_) g_pulses.push_back(us);
}

const int* Servo::history(size_t* n) {
  *n = g_pulses.size();
  return g_pulses.data();
}

ArduinoOTAClass ArduinoOTA;
