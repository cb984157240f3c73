// Stand-in for the core's waveform generator header: the timer1 callback hook. The callback
// runs in the timer interrupt and returns the CPU cycles until it wants to run again; as in the
// core, it also runs at every edge of the other waveforms (the Servo's pulses), earlier than
// that, so it has to check the cycle counter itself.
#pragma once

#include <stdint.h>

extern "C" void setTimer1Callback(uint32_t (*fn)());
