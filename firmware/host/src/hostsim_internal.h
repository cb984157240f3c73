// Between the stand-ins only: the waits that count as the firmware blocking.
#pragma once

#include <stdint.h>

namespace hostsim {

// The clock moves `us` inside a stand-in: counted in waited_us().
void wait_us(uint64_t us);
// One millisecond of waiting for I/O: polls the open sockets (up to 1 ms of wall time while a
// live, unstalled connection may deliver), then moves the clock 1 ms.
void wait_io_ms();
int serial_in_fd();
// A waveform the core's timer interrupt makes on `pin` (the Servo): high for high_us every
// period_us from now on (period_us 0: none). The timer callback also runs at its edges.
void timer_waveform(uint8_t pin, uint32_t high_us, uint32_t period_us);

}  // namespace hostsim
