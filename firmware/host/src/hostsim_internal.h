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

}  // namespace hostsim
