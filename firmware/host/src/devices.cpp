// Servo and OTA stand-ins: the servo remembers every pulse it was sent (so tests see a snap at
// attach) and runs its 50 Hz pulse on the simulated timer interrupt, as the library does
// through the core's waveform generator; OTA is configured and never updates.
#include <vector>

#include "ArduinoOTA.h"
#include "Servo.h"
#include "hostsim_internal.h"

namespace {
std::vector<int> g_pulses;
}

uint8_t Servo::attach(int pin, uint16_t min_us, uint16_t max_us, int value) {
  pin_ = pin;
  // As the library: the range kept within 200-3000 us (it takes a value below 200 as
  // degrees; the firmware never sends one).
  max_ = max_us < 250 ? 250 : max_us > 3000 ? 3000 : max_us;
  min_ = min_us < 200 ? 200 : min_us > max_ ? max_ : min_us;
  attached_ = true;
  pinMode(static_cast<uint8_t>(pin), OUTPUT);
  writeMicroseconds(value);
  return static_cast<uint8_t>(pin);
}

void Servo::detach() {
  if (attached_) hostsim::timer_waveform(static_cast<uint8_t>(pin_), 0, 0);
  attached_ = false;
}

void Servo::writeMicroseconds(int us) {
  if (us < min_) us = min_;
  if (us > max_) us = max_;
  us_ = us;
  if (!attached_) return;
  g_pulses.push_back(us);
  // The pulses come from the core's timer interrupt (startWaveform), as on the board.
  hostsim::timer_waveform(static_cast<uint8_t>(pin_), static_cast<uint32_t>(us), 20000);
}

const int* Servo::history(size_t* n) {
  *n = g_pulses.size();
  return g_pulses.data();
}

ArduinoOTAClass ArduinoOTA;
