// The hardware edge of the host build: a simulated clock that drives the timer interrupt, pins,
// the serial port, the network (Wi-Fi that associates, a TCP socket that can stall and drop),
// the LittleFS and EEPROM backing files, and the reboot hook. Tests and rig-host steer the
// stand-ins only through this header; the firmware glue never includes it.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include <string>
#include <vector>

namespace hostsim {

// --- clock and timer -----------------------------------------------------------------------
uint64_t now_us();
// Moves the clock forward, running the timer callback (setTimer1Callback) at each of its due
// times on the way, as the interrupt would. Every wait inside a stand-in goes through here.
void advance_us(uint64_t us);
inline void advance_ms(uint32_t ms) { advance_us(static_cast<uint64_t>(ms) * 1000); }
// rig-host: moves the clock to the wall clock (at most max_us per call).
void follow_wall_clock(uint64_t max_us);
// Microseconds the clock moved inside stand-in calls (waits) since the last reset.
uint64_t waited_us();
void reset_waited();

// --- pins ------------------------------------------------------------------------------------
struct Edge {
  uint64_t t_us;
  uint8_t pin;
  uint8_t level;
};
int pin_level(uint8_t pin);          // what digitalWrite last drove, or the input level
int pin_mode(uint8_t pin);           // -1: never set
// Drives an input from outside (a switch); -1 lets it float (INPUT_PULLUP then reads HIGH).
void set_input(uint8_t pin, int level);
// The arc's mechanism: a counter of step pulses (DIR high = forward) and an endstop switch
// that is pressed at or below endstop_deg. The endstop pin reads pressed_level there, else
// the other level.
struct ArcMechanism {
  uint8_t step_pin, dir_pin, endstop_pin;
  int pressed_level;
  float steps_per_deg;
  float endstop_deg;
  float start_deg;
};
void mech_arc(const ArcMechanism& m);
float mech_arc_deg();
// Every output edge of `pin` from now on is recorded (steps, direction).
void record_pin(uint8_t pin);
const std::vector<Edge>& edges();
void clear_edges();

// --- serial ----------------------------------------------------------------------------------
// Default: the test feeds input and reads output in memory.
void serial_feed(const std::string& text);
std::string serial_take();
// rig-host: the console on file descriptors (stdin/stdout or a pty master).
void serial_use_fds(int in_fd, int out_fd);

// --- network ---------------------------------------------------------------------------------
// The simulated network: with a broker set, Wi-Fi associates (any SSID, after assoc_ms) and
// every TCP connect goes to this broker, whatever host the firmware names.
void net_set_broker(const char* host, uint16_t port);
void net_set_assoc_ms(uint32_t ms);
// A stalled link passes nothing either way and the socket stays "connected", as when the
// radio drops: the send buffer fills and waits run into their timeouts.
void net_set_stalled(bool stalled);
// The TCP connection dies at once (RST): the broker sees it vanish, the firmware sees
// connected() false.
void net_drop();
uint32_t net_connects();  // TCP connections made so far
uint32_t wifi_begins();   // WiFi.begin() calls so far

// --- storage ---------------------------------------------------------------------------------
// LittleFS paths map to files under dir; the EEPROM sector is the file eeprom_path.
void fs_set_root(const char* dir);
void eeprom_set_path(const char* path);

// --- reboot ----------------------------------------------------------------------------------
void set_restart_handler(void (*fn)());
uint32_t restarts();

}  // namespace hostsim
