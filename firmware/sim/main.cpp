// rig-sim: rigcore on simulated mechanics, spoken to over MQTT, in scaled rig time.
// It must stay a thin shell: every protocol decision is rigcore's, every mechanism sim_model's.
#include <errno.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include <algorithm>

#include "codec.h"
#include "config.h"
#include "log.h"
#include "sim_model.h"
#include "transport.h"

namespace sim {

namespace {
LogLevel g_level = LogLevel::kInfo;
void vlog(LogLevel level, const char* tag, const char* fmt, va_list ap) {
  if (static_cast<int>(level) > static_cast<int>(g_level)) return;
  fprintf(stderr, "rig-sim %s: ", tag);
  vfprintf(stderr, fmt, ap);
  fputc('\n', stderr);
}
}  // namespace

void set_log_level(LogLevel level) { g_level = level; }
#define SIM_LOG(name, level, tag)   \
  void name(const char* fmt, ...) { \
    va_list ap;                     \
    va_start(ap, fmt);              \
    vlog(level, tag, fmt, ap);      \
    va_end(ap);                     \
  }
SIM_LOG(log_error, LogLevel::kError, "error")
SIM_LOG(log_info, LogLevel::kInfo, "info")
SIM_LOG(log_debug, LogLevel::kDebug, "debug")
#undef SIM_LOG

}  // namespace sim

namespace {

constexpr double kMinTimeScale = 0.1;
constexpr double kMaxTimeScale = 200.0;  // 1 ms rig steps: 200k core loops per wall second
constexpr int kServiceMs = 1;       // the shortest socket wait per pass (wall ms)
// While an axis moves or settles: the socket wait per pass in rig time. When the sim wakes, rig
// time catches up in 1 ms steps, so the motion is the same; what the rig publishes meanwhile
// (state, arrived) reaches the wire up to this late, as a Wi-Fi rig's would. A command still
// wakes it at once. At time scale 1 a 1 ms wait woke each moving rig-sim 1000 times a second.
constexpr double kMovingServiceRigMs = 5.0;
constexpr int kIdleServiceMs = 20;  // and while the rig waits for a command: a command still
                                    // wakes it at once, and rig time catches up before it runs
constexpr uint32_t kMaxTicksPerPass = 2000;  // then serve the socket again
constexpr double kStartTimeoutS = 10.0;
constexpr double kBackoffFirstS = 1.0;
constexpr double kBackoffMaxS = 8.0;
constexpr double kRetryUnansweredS = 0.2;
constexpr int kSimRssi = -50;
constexpr size_t kConfigFileMax = 4096;
constexpr size_t kPasswordMax = 256;

volatile sig_atomic_t g_stop = 0;
void on_signal(int) { g_stop = 1; }

double wall_s() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<double>(ts.tv_sec) + static_cast<double>(ts.tv_nsec) * 1e-9;
}

// A failure no retry mends (a refused login, a failed TLS handshake): one line, exit 1.
int fail(const char* why) {
  fprintf(stderr, "rig-sim: %s\n", why);
  return 1;
}

int usage(const char* why) {
  fprintf(stderr,
          "rig-sim: %s\n"
          "usage: rig-sim --broker HOST:PORT --rig-id ID [--time-scale N] [--config FILE]\n"
          "               [--username USER [--password-file FILE]] [--tls-ca FILE]\n"
          "               [--fault NAME]... [--log-level error|info|debug]\n"
          "faults: endstop-never, arc-stall, reboot-after:N, drop-connection:T, slow-settle\n",
          why);
  return 2;
}

// Reads a JSON object of config keys through the same codec set_config uses.
bool load_config(const char* path, rigcore::Config* cfg, char* why, size_t why_len) {
  FILE* f = fopen(path, "rb");
  if (!f) {
    snprintf(why, why_len, "cannot read config %s: %s", path, strerror(errno));
    return false;
  }
  static char body[kConfigFileMax + 1];  // read past the limit to report it
  size_t n = fread(body, 1, kConfigFileMax + 1, f);
  fclose(f);
  if (n > kConfigFileMax) {
    snprintf(why, why_len, "config %s is over %zu bytes", path, kConfigFileMax);
    return false;
  }
  static rigcore::Codec codec;
  char msg_buf[rigcore::kMsgMax];
  rigcore::Text msg(msg_buf, sizeof(msg_buf));
  rigcore::Err err = codec.read_config_file(body, n, *cfg, cfg, msg);
  if (err != rigcore::Err::kOk) {
    snprintf(why, why_len, "config %s: %s %s", path, rigcore::err_name(err), msg.c_str());
    return false;
  }
  return true;
}

// The login password, from a file (never the command line, which any local user can read):
// its first line, without trailing white space. Warns, as hostd does, when others can read it.
bool read_password(const char* path, char* out, size_t cap, char* why, size_t why_len) {
  FILE* f = fopen(path, "rb");
  if (!f) {
    snprintf(why, why_len, "--password-file %s: %s", path, strerror(errno));
    return false;
  }
  struct stat st;
  bool others = fstat(fileno(f), &st) == 0 && (st.st_mode & 077) != 0;
  size_t n = fread(out, 1, cap, f);
  fclose(f);
  if (n == cap) {
    snprintf(why, why_len, "--password-file %s: over %zu bytes", path, cap - 1);
    return false;
  }
  out[n] = '\0';
  char* nl = strpbrk(out, "\r\n");
  if (nl) *nl = '\0';
  n = strlen(out);
  while (n > 0 && (out[n - 1] == ' ' || out[n - 1] == '\t')) out[--n] = '\0';
  if (n == 0) {
    snprintf(why, why_len, "--password-file %s: the file is empty", path);
    return false;
  }
  if (others) {
    fprintf(stderr, "rig-sim: warning: password file %s can be read by other users (mode %o); "
            "`chmod 600 %s`\n", path, static_cast<unsigned>(st.st_mode & 0777), path);
  }
  return true;
}

// Watches what rigcore publishes, for the faults that react to it (reboot-after:N).
class TapSink : public rigcore::Sink {
 public:
  explicit TapSink(rigcore::Sink& inner) : inner_(inner) {}
  void publish(rigcore::Topic t, const char* payload, size_t len) override {
    if (t == rigcore::Topic::kEvent && strstr(payload, "\"ev\":\"arrived\"")) ++arrivals;
    if (t == rigcore::Topic::kAck && strstr(payload, "\"ok\":true")) last_ack_ok = true;
    inner_.publish(t, payload, len);
  }
  uint32_t arrivals = 0;
  bool last_ack_ok = false;

 private:
  rigcore::Sink& inner_;
};

struct App : sim::MqttTransport::Handler {
  sim::SimRig* rig = nullptr;
  uint32_t now_ms = 0;
  bool ready_printed = false;
  const char* rig_id = "";
  const char* broker = "";
  double scale = 1;
  double start = 0;
  uint32_t rig_now() const { return static_cast<uint32_t>((wall_s() - start) * 1000.0 * scale); }
  // Advance rig time in 1 ms steps up to the wall clock (bounded per call).
  void catch_up() {
    uint32_t target = rig_now();
    for (uint32_t n = 0; now_ms != target && n < kMaxTicksPerPass; ++n) {
      ++now_ms;
      rig->tick(now_ms);
    }
  }
  // A command is taken at the rig time it arrives, not at the end of the last idle wait.
  void on_command(const char* payload, size_t len) override {
    catch_up();
    rig->handle(payload, len, now_ms);
  }
  // Nothing changes in rig time but by a command: the socket may be waited on longer.
  bool idle() const {
    rigcore::Mode m = rig->rig().mode();
    return !rig->rig().axes_moving() && m != rigcore::Mode::kHoming &&
           m != rigcore::Mode::kMoving && m != rigcore::Mode::kSettling;
  }
  void on_ready() override {
    rig->rig().on_connect(now_ms);
    if (!ready_printed) {
      ready_printed = true;
      printf("rig-sim ready rig_id=%s broker=%s time_scale=%g\n", rig_id, broker, scale);
      fflush(stdout);
    }
    sim::log_info("connected to %s as %s", broker, rig_id);
  }
};

}  // namespace

int main(int argc, char** argv) {
  const char* broker = nullptr;
  const char* rig_id = nullptr;
  const char* config_path = nullptr;
  const char* username = nullptr;
  const char* password_file = nullptr;
  const char* tls_ca = nullptr;
  double scale = 1.0;
  sim::Faults faults;
  char why[256];
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    const char* v = i + 1 < argc ? argv[i + 1] : nullptr;
    if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) return usage("protocol simulator"), 0;
    if (!v) {
      snprintf(why, sizeof(why), "%s needs a value", a);
      return usage(why);
    }
    ++i;
    if (strcmp(a, "--broker") == 0) {
      broker = v;
    } else if (strcmp(a, "--rig-id") == 0) {
      rig_id = v;
    } else if (strcmp(a, "--time-scale") == 0) {
      char* end = nullptr;
      scale = strtod(v, &end);
      if (end == v || *end != '\0' || !(scale >= kMinTimeScale && scale <= kMaxTimeScale)) {
        snprintf(why, sizeof(why), "--time-scale %s: need a number in [%g, %g]", v,
                 kMinTimeScale, kMaxTimeScale);
        return usage(why);
      }
    } else if (strcmp(a, "--config") == 0) {
      config_path = v;
    } else if (strcmp(a, "--username") == 0) {
      if (!*v || strlen(v) > 64) return usage("--username: 1-64 characters");
      username = v;
    } else if (strcmp(a, "--password-file") == 0) {
      password_file = v;
    } else if (strcmp(a, "--password") == 0) {
      return usage("--password: a password on the command line is visible to every local "
                   "user; put it in a file (mode 0600) and give --password-file");
    } else if (strcmp(a, "--tls-ca") == 0) {
      tls_ca = v;
    } else if (strcmp(a, "--fault") == 0) {
      if (!sim::parse_fault(v, &faults, why, sizeof(why))) return usage(why);
    } else if (strcmp(a, "--log-level") == 0) {
      if (strcmp(v, "error") == 0) sim::set_log_level(sim::LogLevel::kError);
      else if (strcmp(v, "info") == 0) sim::set_log_level(sim::LogLevel::kInfo);
      else if (strcmp(v, "debug") == 0) sim::set_log_level(sim::LogLevel::kDebug);
      else return usage("--log-level: error, info or debug");
    } else {
      snprintf(why, sizeof(why), "unknown option %s", a);
      return usage(why);
    }
  }
  if (!broker) return usage("--broker HOST:PORT is required");
  if (!rig_id) return usage("--rig-id ID is required");
  if (!rigcore::rig_id_valid(rig_id)) return usage("--rig-id: 1-32 chars of [a-z0-9-]");
  if (password_file && !username) return usage("--password-file needs --username");
  char host[128];
  const char* colon = strrchr(broker, ':');
  char* port_end = nullptr;
  long port = colon ? strtol(colon + 1, &port_end, 10) : 0;
  if (!colon || colon == broker || static_cast<size_t>(colon - broker) >= sizeof(host) ||
      *port_end != '\0' || port < 1 || port > 65535) {
    snprintf(why, sizeof(why), "--broker %s: need HOST:PORT", broker);
    return usage(why);
  }
  memcpy(host, broker, static_cast<size_t>(colon - broker));
  host[colon - broker] = '\0';

  rigcore::Config cfg = rigcore::config_defaults();
  if (config_path && !load_config(config_path, &cfg, why, sizeof(why))) {
    fprintf(stderr, "rig-sim: %s\n", why);
    return 2;
  }
  static char password[kPasswordMax + 1];
  if (password_file && !read_password(password_file, password, sizeof(password), why,
                                      sizeof(why))) {
    fprintf(stderr, "rig-sim: %s\n", why);
    return 2;
  }

  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  signal(SIGPIPE, SIG_IGN);

  App app;
  app.rig_id = rig_id;
  app.broker = broker;
  app.scale = scale;
  sim::MqttTransport mqtt(host, static_cast<int>(port), rig_id, app);
  if (!mqtt.ok()) {
    fprintf(stderr, "rig-sim: cannot create an MQTT client\n");
    return 1;
  }
  if ((username && !mqtt.set_login(username, password_file ? password : nullptr, why,
                                   sizeof(why))) ||
      (tls_ca && !mqtt.set_tls(tls_ca, why, sizeof(why)))) {
    fprintf(stderr, "rig-sim: %s\n", why);
    return 2;
  }
  TapSink tap(mqtt);
  static sim::SimRig rig(tap, faults);  // static: no heap for the core, as on the device
  app.rig = &rig;
  rig.rig().set_rssi(kSimRssi);
  rig.boot(cfg, 0);

  double start = wall_s();
  app.start = start;

  // Connect at start: retry for kStartTimeoutS, then give up with exit 1.
  while (!mqtt.connect()) {
    if (mqtt.fatal()[0]) return fail(mqtt.fatal());
    if (g_stop) return 0;
    if (wall_s() - start > kStartTimeoutS) {
      fprintf(stderr, "rig-sim: broker %s unreachable for %.0f s\n", broker, kStartTimeoutS);
      return 1;
    }
    struct timespec pause = {0, 200 * 1000 * 1000};
    nanosleep(&pause, nullptr);
  }

  const int moving_wait_ms = std::max(kServiceMs, static_cast<int>(kMovingServiceRigMs / scale));
  bool link_up = true;  // the socket is open (connected or connecting)
  double retry_at = 0;
  double backoff = kBackoffFirstS;
  bool drop_armed = faults.drop_for_s > 0;
  double dropped_until = 0;
  uint32_t reboots_done = 0;

  while (!g_stop) {
    if (link_up && !mqtt.service(app.idle() ? kIdleServiceMs : moving_wait_ms)) {
      if (mqtt.fatal()[0]) return fail(mqtt.fatal());
      link_up = false;
      // Before the first CONNACK a hang-up is retried soon: it may be a TLS listener.
      retry_at = wall_s() + (app.ready_printed ? backoff : kRetryUnansweredS);
    }
    if (!link_up) {
      struct timespec pause = {0, kServiceMs * 1000 * 1000};
      nanosleep(&pause, nullptr);
    }
    app.catch_up();

    double now = wall_s();
    if (drop_armed && mqtt.connected() && rig.rig().mode() == rigcore::Mode::kMoving) {
      drop_armed = false;
      sim::log_info("fault drop-connection: dropping the connection for %.1f s",
                    static_cast<double>(faults.drop_for_s));
      mqtt.drop();
      link_up = false;
      dropped_until = now + faults.drop_for_s;
      retry_at = dropped_until;
    }
    if (faults.reboot_after && tap.arrivals >= faults.reboot_after * (reboots_done + 1)) {
      ++reboots_done;
      sim::log_info("fault reboot-after:%u: rebooting", faults.reboot_after);
      mqtt.drop();
      rig.boot(cfg, app.now_ms);
      link_up = false;
      retry_at = now;
    }
    // Like the device: never reconnect while an axis moves (connect() would block the steps).
    if (!link_up && now >= retry_at && now >= dropped_until && !rig.rig().axes_moving()) {
      if (mqtt.reconnect()) {
        link_up = true;
        backoff = kBackoffFirstS;
      } else if (mqtt.fatal()[0]) {
        return fail(mqtt.fatal());
      } else {
        backoff = backoff * 2 > kBackoffMaxS ? kBackoffMaxS : backoff * 2;
        retry_at = now + backoff;
      }
    }
  }
  sim::log_info("stopping");
  mqtt.shutdown();
  return 0;
}
