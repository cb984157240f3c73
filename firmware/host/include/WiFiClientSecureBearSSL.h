// Stand-in for the core's BearSSL::WiFiClientSecure (core 3.1.2), the part the glue uses:
// setFingerprint, setSSLVersion, getLastSSLError. There is no TLS in the host build: it is the
// plain WiFiClient underneath, and it records what the glue set, so the glue tests can check
// that broker_fp reaches the TLS client and that the MQTT link goes through it.
#pragma once

#include <string.h>

#include "ESP8266WiFi.h"

#define BR_TLS10 0x0301
#define BR_TLS11 0x0302
#define BR_TLS12 0x0303

namespace BearSSL {

class WiFiClientSecure : public WiFiClient {
 public:
  bool setFingerprint(const uint8_t fingerprint[20]) {
    memcpy(fingerprint_, fingerprint, sizeof(fingerprint_));
    pinned_ = true;
    return true;
  }
  bool setSSLVersion(uint32_t min = BR_TLS10, uint32_t max = BR_TLS12) {
    if (min > max || min < BR_TLS10 || max > BR_TLS12) return false;
    min_ = min;
    max_ = max;
    return true;
  }
  int getLastSSLError(char* dest = nullptr, size_t len = 0) {
    if (dest && len) dest[0] = '\0';
    return 0;
  }
  int connect(const char* host, uint16_t port) override {
    ++connects_;
    return WiFiClient::connect(host, port);
  }
  int connect(IPAddress ip, uint16_t port) override {
    ++connects_;
    return WiFiClient::connect(ip, port);
  }

  // What the glue set, for the tests.
  bool pinned() const { return pinned_; }
  const uint8_t* fingerprint() const { return fingerprint_; }
  uint32_t min_version() const { return min_; }
  uint32_t max_version() const { return max_; }
  unsigned connects() const { return connects_; }
  static WiFiClientSecure* last;  // the glue's one instance
  WiFiClientSecure() { last = this; }

 private:
  uint8_t fingerprint_[20] = {};
  bool pinned_ = false;
  uint32_t min_ = BR_TLS10, max_ = BR_TLS12;
  unsigned connects_ = 0;
};

inline WiFiClientSecure* WiFiClientSecure::last = nullptr;

}  // namespace BearSSL
