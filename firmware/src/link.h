// The MQTT link's socket, made never to wait while the rig runs: writes go out whole or not
// at all (only when the send buffer takes the whole packet, checked with availableForWrite()),
// and reads are offered to PubSubClient only once a whole packet has arrived, so neither its
// write() nor its per-byte read loop can block on a stalled radio.
#pragma once

#include <Client.h>
#include <ESP8266WiFi.h>

class WholePacketClient : public Client {
 public:
  explicit WholePacketClient(WiFiClient& tcp) : tcp_(tcp) {}

  int connect(IPAddress ip, uint16_t port) override {
    reset();
    return tcp_.connect(ip, port);
  }
  int connect(const char* host, uint16_t port) override {
    reset();
    return tcp_.connect(host, port);
  }
  size_t write(uint8_t c) override { return write(&c, 1); }
  size_t write(const uint8_t* buf, size_t size) override {
    if (tcp_.availableForWrite() < static_cast<int>(size)) {
      ++refused_;
      return 0;  // would wait for acks: drop the whole packet instead of part of it
    }
    return tcp_.write(buf, size);
  }
  int available() override {
    int n = tcp_.available();
    if (n <= 0) return 0;
    if (left_ > 0) return n;  // inside a packet already known to be here whole
    uint8_t head[5];
    size_t got = tcp_.peekBytes(head, n < 5 ? static_cast<size_t>(n) : 5);
    uint32_t rem = 0, mult = 1;
    size_t i = 1;
    for (; i < got; ++i) {
      rem += (head[i] & 127u) * mult;
      mult *= 128;
      if (!(head[i] & 128)) break;
    }
    if (i >= got) return 0;  // the length field itself is not complete yet
    uint32_t total = static_cast<uint32_t>(i + 1) + rem;
    // A packet larger than the receive window can never be here whole: let it through (it is
    // larger than PubSubClient's buffer and gets dropped anyway).
    if (total > static_cast<uint32_t>(n) && total <= kWholeMax) return 0;
    left_ = total;
    return n;
  }
  int read() override {
    int c = tcp_.read();
    if (c >= 0 && left_ > 0) --left_;
    return c;
  }
  int read(uint8_t* buf, size_t size) override {
    int n = tcp_.read(buf, size);
    if (n > 0) left_ = left_ > static_cast<uint32_t>(n) ? left_ - static_cast<uint32_t>(n) : 0;
    return n;
  }
  int peek() override { return tcp_.peek(); }
  void flush() override { tcp_.flush(); }
  void stop() override {
    reset();
    tcp_.stop();
  }
  uint8_t connected() override { return tcp_.connected(); }
  operator bool() override { return tcp_.connected(); }

  uint32_t refused() const { return refused_; }

 private:
  static constexpr uint32_t kWholeMax = 2048;  // below lwIP's receive window (4 x 536)
  void reset() { left_ = 0; }
  WiFiClient& tcp_;
  uint32_t left_ = 0;
  uint32_t refused_ = 0;
};
