// The MQTT link's socket, made never to wait while the rig runs: writes go out whole or not
// at all (only when the send buffer takes the whole packet, checked with availableForWrite()),
// and reads are offered to PubSubClient only once a whole packet has arrived, so neither its
// write() nor its per-byte read loop can block on a stalled radio.
//
// What the esp8266 core's WiFiClient does that this works around:
// - write() waits up to the Stream timeout whenever lwIP refuses a chunk, which it also does
//   with room in the send buffer once TCP_SND_QUEUELEN (8) segments are unacked: so the
//   timeout is the connect timeout only while connecting and 0 otherwise.
// - peekBytes() copies from the first received pbuf only, so a fixed header split across two
//   TCP segments could never be peeked whole: the header is taken off the socket instead and
//   handed to PubSubClient from here.
// - stop() and flush() wait up to 300 ms for the peer's acks: they are given 1 ms here.
//
// The socket is the core's WiFiClient, or its BearSSL::WiFiClientSecure when the broker is
// spoken to over TLS: a template, so that each socket's own methods are called (the TLS
// client's flush(ms), stop(ms) and availableForWrite() hide WiFiClient's).
#pragma once

#include <Client.h>
#include <ESP8266WiFi.h>

template <class Socket>
class WholePacketLink : public Client {
 public:
  WholePacketLink(Socket& tcp, uint32_t connect_timeout_ms)
      : tcp_(tcp), connect_timeout_ms_(connect_timeout_ms) {}

  int connect(IPAddress ip, uint16_t port) override {
    reset();
    tcp_.setTimeout(connect_timeout_ms_);  // DNS, the TCP handshake
    int ok = tcp_.connect(ip, port);
    tcp_.setTimeout(0);  // a write that lwIP refuses fails at once instead of waiting
    return ok;
  }
  int connect(const char* host, uint16_t port) override {
    reset();
    tcp_.setTimeout(connect_timeout_ms_);
    int ok = tcp_.connect(host, port);
    tcp_.setTimeout(0);
    return ok;
  }
  size_t write(uint8_t c) override { return write(&c, 1); }
  size_t write(const uint8_t* buf, size_t size) override {
    if (tcp_.availableForWrite() < static_cast<int>(size)) {
      ++refused_;
      return 0;  // would wait for acks: drop the whole packet instead of part of it
    }
    size_t n = tcp_.write(buf, size);
    if (n != size) ++refused_;  // lwIP out of segments: nothing (or the rest) went out
    return n;
  }
  int available() override {
    if (left_ > 0) return buffered() + tcp_.available();  // inside a packet known whole
    // The fixed header: the type byte and a remaining length of 1 to 4 bytes.
    while (head_len_ < 2 || (head_[head_len_ - 1] & 128)) {
      if (head_len_ == sizeof(head_)) break;  // malformed: PubSubClient drops the link
      if (tcp_.available() <= 0) return 0;
      int c = tcp_.read();
      if (c < 0) return 0;
      head_[head_len_++] = static_cast<uint8_t>(c);
    }
    uint32_t rem = 0, mult = 1;
    for (size_t i = 1; i < head_len_; ++i, mult *= 128) rem += (head_[i] & 127u) * mult;
    int n = tcp_.available();
    if (n < 0) n = 0;
    uint32_t total = static_cast<uint32_t>(head_len_) + rem;
    // A packet larger than the receive window can never be here whole: let it through (it is
    // larger than PubSubClient's buffer and gets dropped anyway).
    if (rem > static_cast<uint32_t>(n) && total <= kWholeMax) return 0;
    left_ = total;
    return buffered() + n;
  }
  int read() override {
    int c = head_pos_ < head_len_ ? head_[head_pos_++] : tcp_.read();
    if (head_pos_ == head_len_) head_pos_ = head_len_ = 0;
    if (c >= 0 && left_ > 0) --left_;
    return c;
  }
  int read(uint8_t* buf, size_t size) override {
    size_t got = 0;
    while (got < size && head_pos_ < head_len_) buf[got++] = head_[head_pos_++];
    if (head_pos_ == head_len_) head_pos_ = head_len_ = 0;
    if (got < size) {
      int n = tcp_.read(buf + got, size - got);
      if (n > 0) got += static_cast<size_t>(n);
    }
    uint32_t g = static_cast<uint32_t>(got);
    left_ = left_ > g ? left_ - g : 0;
    return static_cast<int>(got);
  }
  int peek() override { return head_pos_ < head_len_ ? head_[head_pos_] : tcp_.peek(); }
  void flush() override { tcp_.flush(1); }
  void stop() override {
    reset();
    tcp_.stop(1);
  }
  uint8_t connected() override { return tcp_.connected(); }
  operator bool() override { return tcp_.connected(); }

  uint32_t refused() const { return refused_; }

 private:
  static constexpr uint32_t kWholeMax = 2048;  // below lwIP's receive window (4 x 536)
  int buffered() const { return static_cast<int>(head_len_ - head_pos_); }
  void reset() {
    left_ = 0;
    head_len_ = head_pos_ = 0;
  }
  Socket& tcp_;
  uint32_t connect_timeout_ms_;
  uint8_t head_[5];
  size_t head_len_ = 0;  // header bytes taken off the socket
  size_t head_pos_ = 0;  // of those, handed to PubSubClient
  uint32_t left_ = 0;    // bytes of the current (whole) packet not yet handed over
  uint32_t refused_ = 0;
};

using WholePacketClient = WholePacketLink<WiFiClient>;
