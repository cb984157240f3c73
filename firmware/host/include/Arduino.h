// Stand-in for the esp8266 Arduino core's Arduino.h (3.1.2): the subset the firmware uses, with
// the same names and signatures, running on the host build's simulated clock and pins.
#pragma once

#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef bool boolean;
typedef uint8_t byte;

#define HIGH 0x1
#define LOW 0x0
#define INPUT 0x00
#define INPUT_PULLUP 0x02
#define OUTPUT 0x01
#define IRAM_ATTR
#define F_CPU 160000000L
#define microsecondsToClockCycles(a) ((a) * (F_CPU / 1000000L))

// NodeMCU / D1 mini labels -> GPIO numbers, as the core's pins_arduino.h.
constexpr uint8_t D0 = 16, D1 = 5, D2 = 4, D3 = 0, D4 = 2, D5 = 14, D6 = 12, D7 = 13, D8 = 15;

unsigned long millis();
// core_esp8266_features.h: the CPU cycle counter (F_CPU cycles per us, wraps at 2^32).
uint32_t esp_get_cycle_count();
unsigned long micros();
void delay(unsigned long ms);
void yield();
void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t val);
int digitalRead(uint8_t pin);
inline void noInterrupts() {}
inline void interrupts() {}

class Print {
 public:
  virtual ~Print() = default;
  virtual size_t write(uint8_t c) = 0;
  virtual size_t write(const uint8_t* buf, size_t n) {
    size_t done = 0;
    while (done < n && write(buf[done])) ++done;
    return done;
  }
  size_t write(const char* s) { return write(reinterpret_cast<const uint8_t*>(s), strlen(s)); }
  size_t print(const char* s) { return write(s); }
  size_t println(const char* s) { return write(s) + write("\r\n"); }
  size_t println() { return write("\r\n"); }
  size_t printf(const char* fmt, ...) __attribute__((format(printf, 2, 3)));
  virtual void flush() {}
};

class Stream : public Print {
 public:
  virtual int available() = 0;
  virtual int read() = 0;
  virtual int peek() = 0;
  void setTimeout(unsigned long ms) { timeout_ = ms; }

 protected:
  unsigned long timeout_ = 1000;
};

class HardwareSerial : public Stream {
 public:
  void begin(unsigned long baud) { baud_ = baud; }
  int available() override;
  int read() override;
  int peek() override;
  size_t write(uint8_t c) override;
  size_t write(const uint8_t* buf, size_t n) override;
  using Print::write;

 private:
  unsigned long baud_ = 0;
};
extern HardwareSerial Serial;

class EspClass {
 public:
  [[noreturn]] void restart();
  uint32_t getFreeHeap() { return 40000; }
};
extern EspClass ESP;
