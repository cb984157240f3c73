// Stand-in for the core's waveform generator header: the timer1 callback hook. The callback
// runs in the timer interrupt and returns the CPU cycles until it wants to run again.
#pragma once

#include <stdint.h>

extern "C" void setTimer1Callback(uint32_t (*fn)());
