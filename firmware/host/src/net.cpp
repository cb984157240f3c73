// The host build's network: Wi-Fi association on the simulated clock, and WiFiClient over a
// real TCP socket to the one broker of the simulated network, behind lwIP-sized buffers that
// a stall freezes. Waits are simulated time (hostsim::wait_us), so a blocked write shows up as
// the firmware blocking, exactly as long as the core would block.
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "ESP8266WiFi.h"
#include "hostsim.h"
#include "hostsim_internal.h"

namespace {

char g_broker_host[128] = "";
uint16_t g_broker_port = 0;
uint32_t g_assoc_ms = 1500;
bool g_stalled = false;
uint32_t g_connects = 0;
uint32_t g_begins = 0;

constexpr int kMaxClients = 4;
WiFiClient* g_clients[kMaxClients] = {};

void track(WiFiClient* c) {
  for (auto* slot : g_clients) {
    if (slot == c) return;
  }
  for (auto& slot : g_clients) {
    if (!slot) {
      slot = c;
      return;
    }
  }
}
void untrack(WiFiClient* c) {
  for (auto& slot : g_clients) {
    if (slot == c) slot = nullptr;
  }
}

// Wi-Fi station: associating until assoc_at_us, then connected (only where a broker exists).
enum class Assoc { kIdle, kAssociating, kConnected, kNoAp };
Assoc g_assoc = Assoc::kIdle;
uint64_t g_assoc_at_us = 0;

}  // namespace

namespace hostsim {

void net_set_broker(const char* host, uint16_t port) {
  snprintf(g_broker_host, sizeof(g_broker_host), "%s", host);
  g_broker_port = port;
}
void net_set_assoc_ms(uint32_t ms) { g_assoc_ms = ms; }
void net_set_stalled(bool stalled) { g_stalled = stalled; }
void net_drop() {
  for (auto* c : g_clients) {
    if (c) c->kill();
  }
}
uint32_t net_connects() { return g_connects; }
uint32_t wifi_begins() { return g_begins; }

void wait_io_ms() {
  // Only a live socket can bring bytes: then the wall clock has to pass for them too.
  bool live = false;
  for (auto* c : g_clients) live = live || (c && c->connected());
  if (live && !g_stalled) {
    struct timespec ts = {0, 1000 * 1000};
    nanosleep(&ts, nullptr);
    for (auto* c : g_clients) {
      if (c) c->pump();
    }
  }
  wait_us(1000);
}

}  // namespace hostsim

ESP8266WiFiClass WiFi;

wl_status_t ESP8266WiFiClass::begin(const char* ssid, const char* pass) {
  (void)pass;
  ++g_begins;
  snprintf(ssid_, sizeof(ssid_), "%s", ssid);
  // A new begin() restarts the association from scratch, as on the device.
  g_assoc = Assoc::kAssociating;
  g_assoc_at_us = hostsim::now_us() + static_cast<uint64_t>(g_assoc_ms) * 1000;
  return WL_DISCONNECTED;
}

wl_status_t ESP8266WiFiClass::status() {
  if (g_assoc == Assoc::kAssociating && hostsim::now_us() >= g_assoc_at_us) {
    g_assoc = g_broker_port ? Assoc::kConnected : Assoc::kNoAp;
  }
  switch (g_assoc) {
    case Assoc::kIdle:
      return WL_IDLE_STATUS;
    case Assoc::kAssociating:
      return WL_DISCONNECTED;
    case Assoc::kConnected:
      return WL_CONNECTED;
    case Assoc::kNoAp:
      return WL_NO_SSID_AVAIL;
  }
  return WL_DISCONNECTED;
}

bool ESP8266WiFiClass::disconnect(bool) {
  g_assoc = Assoc::kIdle;
  return true;
}

int32_t ESP8266WiFiClass::RSSI() { return status() == WL_CONNECTED ? -55 : 31; }

bool WiFiClient::default_nodelay_ = false;

WiFiClient::~WiFiClient() {
  close_socket();  // the core drops its reference: lwIP closes, nobody waits
  untrack(this);
}

int WiFiClient::connect(IPAddress, uint16_t port) { return connect("0.0.0.0", port); }

int WiFiClient::connect(const char* host, uint16_t port) {
  (void)host;
  (void)port;
  stop();
  if (WiFi.status() != WL_CONNECTED) return 0;
  if (g_stalled) {
    hostsim::wait_us(static_cast<uint64_t>(timeout_) * 1000);  // SYN never answered
    return 0;
  }
  addrinfo hints = {};
  hints.ai_family = AF_INET;
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* res = nullptr;
  char port_s[8];
  snprintf(port_s, sizeof(port_s), "%u", static_cast<unsigned>(g_broker_port));
  if (getaddrinfo(g_broker_host, port_s, &hints, &res) != 0 || !res) return 0;
  int fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  bool ok = fd >= 0 && ::connect(fd, res->ai_addr, res->ai_addrlen) == 0;
  freeaddrinfo(res);
  if (!ok) {
    if (fd >= 0) close(fd);
    return 0;
  }
  fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
  fd_ = fd;
  open_ = true;
  tx_len_ = rx_len_ = tx_segs_ = 0;
  setNoDelay(default_nodelay_);  // the core: setNoDelay(defaultNoDelay) on each connect
  ++g_connects;
  track(this);
  return 1;
}

void WiFiClient::setNoDelay(bool on) {
  if (fd_ < 0) return;  // the core: no connection, nothing to set
  nodelay_ = on;
  int v = on ? 1 : 0;
  setsockopt(fd_, IPPROTO_TCP, TCP_NODELAY, &v, sizeof(v));
}

void WiFiClient::pump() {
  if (fd_ < 0 || g_stalled) return;
  while (tx_len_ > 0) {
    ssize_t n = send(fd_, tx_, tx_len_, MSG_NOSIGNAL);
    if (n <= 0) {
      if (n < 0 && errno != EAGAIN && errno != EINTR) open_ = false;
      break;
    }
    memmove(tx_, tx_ + n, tx_len_ - static_cast<size_t>(n));
    tx_len_ -= static_cast<size_t>(n);
    if (tx_len_ == 0) tx_segs_ = 0;
  }
  while (rx_len_ < kRecvWindow) {
    ssize_t n = recv(fd_, rx_ + rx_len_, kRecvWindow - rx_len_, 0);
    if (n > 0) {
      rx_len_ += static_cast<size_t>(n);
      continue;
    }
    if (n == 0 || (errno != EAGAIN && errno != EINTR)) open_ = false;  // peer closed or reset
    break;
  }
}

size_t WiFiClient::write(const uint8_t* buf, size_t size) {
  if (!open_) return 0;
  pump();
  size_t done = 0;
  uint64_t waited = 0;
  for (;;) {
    // lwIP refuses the chunk (ERR_MEM) once TCP_SND_QUEUELEN segments wait for acks.
    size_t room = tx_segs_ < kSendQueue ? kSendBuffer - tx_len_ : 0;
    size_t n = size - done < room ? size - done : room;
    memcpy(tx_ + tx_len_, buf + done, n);
    tx_len_ += n;
    done += n;
    if (n) ++tx_segs_;
    pump();
    if (done == size || !open_ || waited >= timeout_) break;
    // The core waits in 1 ms steps for the peer's acks, up to the Stream timeout.
    hostsim::wait_io_ms();
    ++waited;
  }
  return done;
}

int WiFiClient::available() {
  pump();
  return static_cast<int>(rx_len_);
}

int WiFiClient::read() {
  uint8_t c;
  return read(&c, 1) == 1 ? c : -1;
}

int WiFiClient::read(uint8_t* buf, size_t size) {
  pump();
  size_t n = size < rx_len_ ? size : rx_len_;
  memcpy(buf, rx_, n);
  memmove(rx_, rx_ + n, rx_len_ - n);
  rx_len_ -= n;
  return static_cast<int>(n);
}

int WiFiClient::peek() {
  pump();
  return rx_len_ ? rx_[0] : -1;
}

size_t WiFiClient::peekBytes(uint8_t* buf, size_t size) {
  pump();
  // The core waits up to the timeout for `size` bytes, then copies from the first pbuf only.
  size_t n = size < rx_len_ ? size : rx_len_;
  memcpy(buf, rx_, n);
  return n;
}

int WiFiClient::availableForWrite() {
  pump();
  return open_ ? static_cast<int>(kSendBuffer - tx_len_) : 0;
}

bool WiFiClient::flush(unsigned int max_wait_ms) {
  if (max_wait_ms == 0) max_wait_ms = 300;  // WIFICLIENT_MAX_FLUSH_WAIT_MS
  pump();
  unsigned int idle = 0;
  while (open_ && tx_len_ > 0 && idle < max_wait_ms) {
    size_t before = tx_len_;
    hostsim::wait_io_ms();
    pump();
    idle = tx_len_ == before ? idle + 1 : 0;
  }
  return !open_ || tx_len_ == 0;
}

bool WiFiClient::stop(unsigned int max_wait_ms) {
  bool acked = flush(max_wait_ms);
  close_socket();
  return acked;
}

void WiFiClient::close_socket() {
  if (fd_ >= 0) close(fd_);
  fd_ = -1;
  open_ = false;
  tx_len_ = rx_len_ = tx_segs_ = 0;
}

void WiFiClient::kill() {
  if (fd_ >= 0) {
    linger l = {1, 0};  // close with RST: the broker sees the connection vanish
    setsockopt(fd_, SOL_SOCKET, SO_LINGER, &l, sizeof(l));
  }
  close_socket();
}

uint8_t WiFiClient::connected() {
  pump();
  return open_ || rx_len_ > 0;
}

uint8_t WiFiClient::status() { return open_ ? 4 : 0; }
