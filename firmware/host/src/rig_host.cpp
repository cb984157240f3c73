// rig-host: the ESP8266 firmware (firmware/src, unchanged) running on Linux against the
// stand-ins, in real time: a directory stands in for LittleFS, a pty (or stdin/stdout) for the
// USB serial port, and --broker for the network the rig's Wi-Fi would join.
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <string>

#include "board.h"
#include "config.h"
#include "hostsim.h"

void setup();
void loop();

namespace {

constexpr const char* kSerialFdEnv = "ARCSCAN_RIG_HOST_SERIAL_FD";
constexpr const char* kArcEnv = "ARCSCAN_RIG_HOST_ARC_DEG";  // the mechanism survives a reset
constexpr uint64_t kMaxCatchUpUs = 100000;  // a stalled host never replays more than this
char** g_argv = nullptr;
int g_serial_master = -1;
volatile sig_atomic_t g_stop = 0;

void on_signal(int) { g_stop = 1; }

int usage(const char* why) {
  fprintf(stderr,
          "rig-host: %s\n"
          "usage: rig-host --fs DIR [--serial-pty] [--broker HOST:PORT] [--eeprom FILE]\n"
          "  --fs DIR          the board's LittleFS (settings.json, rig-config.json as files)\n"
          "  --serial-pty      serve the console on a new pty; prints 'serial: /dev/pts/N'\n"
          "                    (default: the console is stdin/stdout)\n"
          "  --broker H:P      the network: Wi-Fi associates, every TCP connect goes to H:P\n"
          "  --eeprom FILE     the EEPROM sector (calibration); default DIR.eeprom\n",
          why);
  return 2;
}

// ESP.restart(): the same program again, as a board comes back from reset: the TCP socket
// closes without DISCONNECT (the broker sends the will), the serial port stays.
void restart() {
  if (g_serial_master >= 0) {
    fcntl(g_serial_master, F_SETFD, 0);  // keep the pty across exec
    char fd[16];
    snprintf(fd, sizeof(fd), "%d", g_serial_master);
    setenv(kSerialFdEnv, fd, 1);
  }
  char deg[32];
  snprintf(deg, sizeof(deg), "%.6f", static_cast<double>(hostsim::mech_arc_deg()));
  setenv(kArcEnv, deg, 1);
  fflush(stdout);
  execv("/proc/self/exe", g_argv);
  perror("rig-host: restart");
  _exit(1);
}

int open_pty(bool announce) {
  int m = -1;
  const char* inherited = getenv(kSerialFdEnv);
  if (inherited) {
    m = atoi(inherited);
    unsetenv(kSerialFdEnv);
  } else {
    m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) != 0 || unlockpt(m) != 0) return -1;
  }
  fcntl(m, F_SETFD, FD_CLOEXEC);
  const char* name = ptsname(m);
  if (!name) return -1;
  // Hold the other end open, raw (no echo, no line editing), so the port behaves like a UART
  // whether or not a terminal program is attached.
  int s = open(name, O_RDWR | O_NOCTTY | O_CLOEXEC);
  if (s >= 0) {
    termios t;
    if (tcgetattr(s, &t) == 0) {
      cfmakeraw(&t);
      tcsetattr(s, TCSANOW, &t);
    }
  }
  if (announce && !inherited) {
    printf("serial: %s\n", name);
    fflush(stdout);
  }
  return m;
}

}  // namespace

int main(int argc, char** argv) {
  g_argv = argv;
  const char* fs = nullptr;
  const char* broker = nullptr;
  const char* eeprom = nullptr;
  bool pty = false;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) return usage("the rig firmware on Linux"), 0;
    if (strcmp(a, "--serial-pty") == 0) {
      pty = true;
      continue;
    }
    if (i + 1 >= argc) {
      char why[64];
      snprintf(why, sizeof(why), "%s needs a value", a);
      return usage(why);
    }
    const char* v = argv[++i];
    if (strcmp(a, "--fs") == 0) {
      fs = v;
    } else if (strcmp(a, "--broker") == 0) {
      broker = v;
    } else if (strcmp(a, "--eeprom") == 0) {
      eeprom = v;
    } else {
      char why[96];
      snprintf(why, sizeof(why), "unknown option %s", a);
      return usage(why);
    }
  }
  if (!fs) return usage("--fs DIR is required");
  struct stat st;
  if (stat(fs, &st) != 0 || !S_ISDIR(st.st_mode)) {
    fprintf(stderr, "rig-host: --fs %s: not a directory\n", fs);
    return 2;
  }
  if (broker) {
    const char* colon = strrchr(broker, ':');
    char* end = nullptr;
    long port = colon ? strtol(colon + 1, &end, 10) : 0;
    if (!colon || colon == broker || *end != '\0' || port < 1 || port > 65535) {
      char why[160];
      snprintf(why, sizeof(why), "--broker %s: need HOST:PORT", broker);
      return usage(why);
    }
    std::string host(broker, static_cast<size_t>(colon - broker));
    hostsim::net_set_broker(host.c_str(), static_cast<uint16_t>(port));
  }
  std::string root(fs);
  while (root.size() > 1 && root.back() == '/') root.pop_back();
  std::string eeprom_path = eeprom ? eeprom : root + ".eeprom";
  hostsim::fs_set_root(root.c_str());
  hostsim::eeprom_set_path(eeprom_path.c_str());

  if (pty) {
    g_serial_master = open_pty(true);
    if (g_serial_master < 0) {
      fprintf(stderr, "rig-host: cannot open a pty: %s\n", strerror(errno));
      return 1;
    }
    hostsim::serial_use_fds(g_serial_master, g_serial_master);
  } else {
    hostsim::serial_use_fds(0, 1);
  }
  hostsim::set_restart_handler(restart);
  // The bench: an arc that stands at 0 deg with its endstop at -98 deg (the default gearing
  // and arc_home), the e-stop released (its NC contact holds the input low).
  const char* arc_env = getenv(kArcEnv);
  float start_deg = arc_env ? strtof(arc_env, nullptr) : 0.0f;
  unsetenv(kArcEnv);
  hostsim::mech_arc({board::kPinStep, board::kPinDir, board::kPinEndstop,
                     board::kEndstopPressedLevel ? HIGH : LOW,
                     rigcore::steps_per_deg(rigcore::config_defaults()), -98.0f, start_deg});
  hostsim::set_input(board::kPinEstop, board::kEstopPressedLevel ? LOW : HIGH);
  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  signal(SIGPIPE, SIG_IGN);

  setup();
  while (!g_stop) {
    hostsim::follow_wall_clock(kMaxCatchUpUs);
    loop();
    struct timespec pause = {0, 500 * 1000};
    nanosleep(&pause, nullptr);
  }
  // Power off: no DISCONNECT, so the broker publishes the rig's will, as for a real board.
  return 0;
}
