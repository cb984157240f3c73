// Stand-in for ESP8266WiFi (core 3.1.2): the station interface and WiFiClient. WiFiClient is a
// real TCP socket behind an lwIP-sized send buffer; it waits the way the core does (a write
// that does not fit, in bytes or in queued segments, waits up to the Stream timeout for the
// peer's acks, in simulated time; stop() and flush() wait for the acks too).
#pragma once

#include "Arduino.h"
#include "Client.h"

enum wl_status_t {
  WL_NO_SHIELD = 255,
  WL_IDLE_STATUS = 0,
  WL_NO_SSID_AVAIL = 1,
  WL_SCAN_COMPLETED = 2,
  WL_CONNECTED = 3,
  WL_CONNECT_FAILED = 4,
  WL_CONNECTION_LOST = 5,
  WL_WRONG_PASSWORD = 6,
  WL_DISCONNECTED = 7
};
enum WiFiMode_t { WIFI_OFF = 0, WIFI_STA = 1, WIFI_AP = 2, WIFI_AP_STA = 3 };

class ESP8266WiFiClass {
 public:
  bool mode(WiFiMode_t m) { mode_ = m; return true; }
  wl_status_t begin(const char* ssid, const char* pass);
  wl_status_t status();
  bool disconnect(bool wifioff = false);
  int32_t RSSI();
  bool setAutoReconnect(bool on) { auto_ = on; return true; }
  void persistent(bool on) { persistent_ = on; }
  const char* SSID() const { return ssid_; }

 private:
  WiFiMode_t mode_ = WIFI_OFF;
  bool auto_ = true;
  bool persistent_ = true;
  char ssid_[33] = "";
};
extern ESP8266WiFiClass WiFi;

class WiFiClient : public Client {
 public:
  // lwIP's "lower memory" build: TCP_MSS 536, TCP_SND_BUF 2 * TCP_MSS, TCP_WND 4 * TCP_MSS,
  // TCP_SND_QUEUELEN 8 (segments queued until acked: each write() is one at least).
  static constexpr size_t kSendBuffer = 1072;
  static constexpr size_t kRecvWindow = 2144;
  static constexpr size_t kSendQueue = 8;

  WiFiClient() = default;
  ~WiFiClient() override;
  WiFiClient(const WiFiClient&) = delete;
  WiFiClient& operator=(const WiFiClient&) = delete;

  int connect(IPAddress ip, uint16_t port) override;
  int connect(const char* host, uint16_t port) override;
  size_t write(uint8_t c) override { return write(&c, 1); }
  size_t write(const uint8_t* buf, size_t size) override;
  int available() override;
  int read() override;
  int read(uint8_t* buf, size_t size) override;
  int peek() override;
  // The core copies from the first received pbuf (TCP segment) only; here from all of rx_.
  size_t peekBytes(uint8_t* buf, size_t size);
  int availableForWrite();
  // As the core: wait for the peer's acks until nothing moved for max_wait_ms (0: 300 ms);
  // flush() and stop() are flush(0) and stop(0).
  bool flush(unsigned int max_wait_ms);
  bool stop(unsigned int max_wait_ms);
  void flush() override { flush(0); }
  void stop() override { stop(0); }
  uint8_t connected() override;
  operator bool() override { return connected(); }
  // As the core: acts on an open connection only; connect() applies the default to each new one.
  void setNoDelay(bool on);
  bool getNoDelay() const { return fd_ >= 0 && nodelay_; }
  static void setDefaultNoDelay(bool on) { default_nodelay_ = on; }
  static bool getDefaultNoDelay() { return default_nodelay_; }
  uint8_t status();

  // The host network pumps every open client (hostsim::net_drop and the clock use this).
  void pump();
  void kill();

 private:
  void close_socket();
  static bool default_nodelay_;
  int fd_ = -1;
  bool open_ = false;        // ESTABLISHED as far as the firmware knows
  bool nodelay_ = false;
  uint8_t tx_[kSendBuffer];
  size_t tx_len_ = 0;
  size_t tx_segs_ = 0;       // writes queued in tx_ (all of them until tx_ drains)
  uint8_t rx_[kRecvWindow];
  size_t rx_len_ = 0;
};
