// The host build's core: simulated clock and timer interrupt, pins, serial, ESP.restart().
// Nothing here sleeps on the wall clock except while real bytes are awaited on a socket.
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <time.h>
#include <unistd.h>

#include <deque>

#include "Arduino.h"
#include "core_esp8266_waveform.h"
#include "hostsim.h"
#include "hostsim_internal.h"

namespace {

uint64_t g_now_us = 0;
uint64_t g_waited_us = 0;
uint32_t (*g_timer_cb)() = nullptr;
uint64_t g_timer_due_us = 0;
uint64_t g_timer_rem_cycles = 0;  // cycles short of a whole microsecond, carried on

constexpr int kPins = 17;

// Waveforms on timer1 besides the callback (the Servo's pulses).
struct Wave {
  uint64_t start_us;
  uint32_t high_us, period_us;  // period_us 0: none
};
Wave g_waves[kPins] = {};

// The first edge of any waveform strictly after t, or UINT64_MAX.
uint64_t next_wave_edge(uint64_t t) {
  uint64_t best = UINT64_MAX;
  for (const Wave& w : g_waves) {
    if (!w.period_us) continue;
    uint64_t e = w.start_us;
    if (t >= w.start_us) {
      uint64_t rise = w.start_us + (t - w.start_us) / w.period_us * w.period_us;
      e = rise + w.high_us > t ? rise + w.high_us : rise + w.period_us;
    }
    if (e < best) best = e;
  }
  return best;
}
int g_level[kPins] = {};
int g_drive[kPins];  // an external level on an input, -1: floating
int g_mode[kPins];
bool g_mech = false;
hostsim::ArcMechanism g_arc_mech;
int64_t g_mech_steps = 0;
bool g_recorded[kPins] = {};
std::vector<hostsim::Edge> g_edges;
struct PinInit {
  PinInit() {
    for (int& m : g_mode) m = -1;
    for (int& d : g_drive) d = -1;
  }
} g_pin_init;

std::deque<char> g_serial_in;
std::string g_serial_out;
int g_in_fd = -1, g_out_fd = -1;

void (*g_restart)() = nullptr;
uint32_t g_restarts = 0;

double wall_us() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<double>(ts.tv_sec) * 1e6 + static_cast<double>(ts.tv_nsec) / 1e3;
}
double g_wall_origin = -1;

void serial_pull() {
  if (g_in_fd < 0) return;
  char buf[256];
  for (;;) {
    ssize_t n = ::read(g_in_fd, buf, sizeof(buf));
    if (n <= 0) return;  // EAGAIN, or EIO while no one holds the pty's other end
    g_serial_in.insert(g_serial_in.end(), buf, buf + n);
  }
}

}  // namespace

namespace hostsim {

uint64_t now_us() { return g_now_us; }

void advance_us(uint64_t us) {
  uint64_t end = g_now_us + us;
  while (g_timer_cb) {
    // The core's NMI runs the callback at its own due time and at every other waveform edge,
    // and then re-arms the timer for the cycles the callback returned, counted from then.
    uint64_t edge = next_wave_edge(g_now_us);
    bool by_wave = edge < g_timer_due_us;
    uint64_t at = by_wave ? edge : g_timer_due_us;
    if (at > end) break;
    g_now_us = at;
    uint64_t cycles = g_timer_cb() + (by_wave ? 0 : g_timer_rem_cycles);
    constexpr uint64_t kPerUs = F_CPU / 1000000L;
    uint64_t step = cycles / kPerUs;
    g_timer_rem_cycles = cycles % kPerUs;
    g_timer_due_us = g_now_us + (step ? step : 1);
  }
  g_now_us = end;
}

void timer_waveform(uint8_t pin, uint32_t high_us, uint32_t period_us) {
  if (pin >= kPins) return;
  Wave& w = g_waves[pin];
  if (!period_us) {
    w = {};
    return;
  }
  // A new waveform rises 1 us after it is started (as startWaveform does); a change keeps its
  // phase.
  if (!w.period_us) w.start_us = g_now_us + 1;
  w.high_us = high_us < period_us ? high_us : period_us - 1;
  w.period_us = period_us;
}

void wait_us(uint64_t us) {
  g_waited_us += us;
  advance_us(us);
}

void follow_wall_clock(uint64_t max_us) {
  double w = wall_us();
  if (g_wall_origin < 0) g_wall_origin = w - static_cast<double>(g_now_us);
  double want = w - g_wall_origin;
  if (want <= static_cast<double>(g_now_us)) return;
  uint64_t d = static_cast<uint64_t>(want) - g_now_us;
  if (d > max_us) {
    g_wall_origin += static_cast<double>(d - max_us);  // fell behind: drop the excess
    d = max_us;
  }
  advance_us(d);
}

uint64_t waited_us() { return g_waited_us; }
void reset_waited() { g_waited_us = 0; }

int pin_level(uint8_t pin) {
  if (pin >= kPins) return 0;
  return g_mode[pin] == OUTPUT ? g_level[pin] : digitalRead(pin);
}
int pin_mode(uint8_t pin) { return pin < kPins ? g_mode[pin] : -1; }
void set_input(uint8_t pin, int level) {
  if (pin < kPins) g_drive[pin] = level < 0 ? -1 : level ? HIGH : LOW;
}
void mech_arc(const ArcMechanism& m) {
  g_arc_mech = m;
  g_mech = true;
  g_mech_steps = static_cast<int64_t>(lroundf(m.start_deg * m.steps_per_deg));
}
float mech_arc_deg() { return static_cast<float>(g_mech_steps) / g_arc_mech.steps_per_deg; }
void record_pin(uint8_t pin) {
  if (pin < kPins) g_recorded[pin] = true;
}
const std::vector<Edge>& edges() { return g_edges; }
void clear_edges() { g_edges.clear(); }

void serial_feed(const std::string& text) { g_serial_in.insert(g_serial_in.end(), text.begin(), text.end()); }
std::string serial_take() {
  std::string out;
  out.swap(g_serial_out);
  return out;
}
void serial_use_fds(int in_fd, int out_fd) {
  g_in_fd = in_fd;
  g_out_fd = out_fd;
  if (in_fd >= 0) fcntl(in_fd, F_SETFL, fcntl(in_fd, F_GETFL) | O_NONBLOCK);
}
int serial_in_fd() { return g_in_fd; }

void set_restart_handler(void (*fn)()) { g_restart = fn; }
uint32_t restarts() { return g_restarts; }

}  // namespace hostsim

extern "C" void setTimer1Callback(uint32_t (*fn)()) {
  g_timer_cb = fn;
  g_timer_due_us = g_now_us + 1;
  g_timer_rem_cycles = 0;
}

unsigned long millis() { return static_cast<unsigned long>(g_now_us / 1000); }
uint32_t esp_get_cycle_count() { return static_cast<uint32_t>(g_now_us * (F_CPU / 1000000L)); }
unsigned long micros() { return static_cast<unsigned long>(g_now_us); }
void delay(unsigned long ms) {
  for (unsigned long i = 0; i < ms; ++i) hostsim::wait_io_ms();
}
void yield() {}

void pinMode(uint8_t pin, uint8_t mode) {
  if (pin >= kPins) return;
  g_mode[pin] = mode;
}
void digitalWrite(uint8_t pin, uint8_t val) {
  if (pin >= kPins) return;
  int level = val ? HIGH : LOW;
  if (g_recorded[pin] && g_level[pin] != level) {
    g_edges.push_back({g_now_us, pin, static_cast<uint8_t>(level)});
  }
  if (g_mech && pin == g_arc_mech.step_pin && level == HIGH && g_level[pin] == LOW) {
    g_mech_steps += g_level[g_arc_mech.dir_pin] == HIGH ? 1 : -1;
  }
  g_level[pin] = level;
}
int digitalRead(uint8_t pin) {
  if (pin >= kPins) return LOW;
  if (g_mech && pin == g_arc_mech.endstop_pin) {
    bool pressed = hostsim::mech_arc_deg() <= g_arc_mech.endstop_deg;
    return pressed == (g_arc_mech.pressed_level == HIGH) ? HIGH : LOW;
  }
  if (g_mode[pin] == OUTPUT) return g_level[pin];
  if (g_drive[pin] >= 0) return g_drive[pin];
  return g_mode[pin] == INPUT_PULLUP ? HIGH : LOW;
}

size_t Print::printf(const char* fmt, ...) {
  char buf[512];
  va_list ap;
  va_start(ap, fmt);
  int n = vsnprintf(buf, sizeof(buf), fmt, ap);
  va_end(ap);
  if (n < 0) return 0;
  size_t len = static_cast<size_t>(n) < sizeof(buf) ? static_cast<size_t>(n) : sizeof(buf) - 1;
  return write(reinterpret_cast<const uint8_t*>(buf), len);
}

HardwareSerial Serial;

int HardwareSerial::available() {
  serial_pull();
  return static_cast<int>(g_serial_in.size());
}
int HardwareSerial::read() {
  serial_pull();
  if (g_serial_in.empty()) return -1;
  int c = static_cast<unsigned char>(g_serial_in.front());
  g_serial_in.pop_front();
  return c;
}
int HardwareSerial::peek() {
  serial_pull();
  return g_serial_in.empty() ? -1 : static_cast<unsigned char>(g_serial_in.front());
}
size_t HardwareSerial::write(uint8_t c) { return write(&c, 1); }
size_t HardwareSerial::write(const uint8_t* buf, size_t n) {
  if (g_out_fd < 0) {
    g_serial_out.append(reinterpret_cast<const char*>(buf), n);
    return n;
  }
  size_t done = 0;
  while (done < n) {
    ssize_t w = ::write(g_out_fd, buf + done, n - done);
    if (w > 0) {
      done += static_cast<size_t>(w);
    } else if (w < 0 && errno == EINTR) {
      continue;
    } else {
      break;  // nobody reads (or the buffer is full): the UART would drop it too
    }
  }
  return n;
}

EspClass ESP;
void EspClass::restart() {
  ++g_restarts;
  if (g_restart) g_restart();
  fflush(stdout);
  _exit(0);
}
