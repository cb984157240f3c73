// PubSubClient 2.8's behaviour over the host's Client: MQTT 3.1.1 packets built in one buffer
// and sent with one write(); waits (CONNACK, each byte of a packet) poll available() up to the
// socket timeout on the simulated clock, as the library's loops poll millis().
#include "PubSubClient.h"

#include "hostsim_internal.h"

namespace {
constexpr uint8_t kConnect = 0x10, kConnack = 0x20, kPublish = 0x30, kPuback = 0x40,
                  kSubscribe = 0x82, kPingreq = 0xC0, kPingresp = 0xD0, kDisconnect = 0xE0;
}  // namespace

bool PubSubClient::setBufferSize(uint16_t size) {
  if (size == 0) return false;
  uint8_t* b = static_cast<uint8_t*>(realloc(buffer_, size));
  if (!b) return false;
  buffer_ = b;
  buffer_size_ = size;
  return true;
}

uint32_t PubSubClient::put_string(const char* s, uint32_t at) {
  size_t n = strlen(s);
  buffer_[at++] = static_cast<uint8_t>(n >> 8);
  buffer_[at++] = static_cast<uint8_t>(n & 0xFF);
  memcpy(buffer_ + at, s, n);
  return at + static_cast<uint32_t>(n);
}

// The body starts at buffer_[MQTT_MAX_HEADER_SIZE]; the header goes right in front of it.
bool PubSubClient::write_packet(uint8_t header, uint32_t body_len) {
  uint8_t len_bytes[4];
  int n = 0;
  uint32_t rem = body_len;
  do {
    uint8_t d = rem % 128;
    rem /= 128;
    if (rem) d |= 0x80;
    len_bytes[n++] = d;
  } while (rem && n < 4);
  uint32_t start = MQTT_MAX_HEADER_SIZE - 1 - static_cast<uint32_t>(n);
  buffer_[start] = header;
  memcpy(buffer_ + start + 1, len_bytes, static_cast<size_t>(n));
  size_t total = 1 + static_cast<size_t>(n) + body_len;
  size_t rc = client_->write(buffer_ + start, total);
  last_out_ = millis();
  return rc == total;
}

bool PubSubClient::connect(const char* id, const char* user, const char* pass,
                           const char* will_topic, uint8_t will_qos, bool will_retain,
                           const char* will_message) {
  if (connected()) return true;
  if (!buffer_ && !setBufferSize(256)) return false;
  if (client_->connect(domain_, port_) != 1) {
    state_ = MQTT_CONNECT_FAILED;
    return false;
  }
  next_id_ = 1;
  uint32_t at = MQTT_MAX_HEADER_SIZE;
  const uint8_t proto[] = {0x00, 0x04, 'M', 'Q', 'T', 'T', MQTT_VERSION};
  memcpy(buffer_ + at, proto, sizeof(proto));
  at += sizeof(proto);
  uint8_t flags = 0x02;  // clean session
  if (will_topic) flags |= 0x04 | static_cast<uint8_t>(will_qos << 3) | (will_retain ? 0x20 : 0);
  if (user) flags |= 0x80;
  if (user && pass) flags |= 0x40;
  buffer_[at++] = flags;
  buffer_[at++] = static_cast<uint8_t>(keepalive_s_ >> 8);
  buffer_[at++] = static_cast<uint8_t>(keepalive_s_ & 0xFF);
  at = put_string(id, at);
  if (will_topic) {
    at = put_string(will_topic, at);
    at = put_string(will_message, at);
  }
  if (user) at = put_string(user, at);
  if (user && pass) at = put_string(pass, at);
  write_packet(kConnect, at - MQTT_MAX_HEADER_SIZE);
  last_in_ = last_out_ = millis();
  while (!client_->available()) {
    if (millis() - last_in_ >= socket_timeout_s_ * 1000UL) {
      state_ = MQTT_CONNECTION_TIMEOUT;
      client_->stop();
      return false;
    }
    hostsim::wait_io_ms();
  }
  uint8_t len_len = 0;
  uint32_t len = read_packet(&len_len);
  if (len == 4 && (buffer_[0] & 0xF0) == kConnack) {
    if (buffer_[3] == 0) {
      last_in_ = millis();
      ping_outstanding_ = false;
      state_ = MQTT_CONNECTED;
      return true;
    }
    state_ = buffer_[3];
  }
  client_->stop();
  return false;
}

bool PubSubClient::read_byte(uint8_t* out) {
  unsigned long start = millis();
  while (!client_->available()) {
    if (millis() - start >= socket_timeout_s_ * 1000UL) return false;
    hostsim::wait_io_ms();
  }
  *out = static_cast<uint8_t>(client_->read());
  return true;
}

// Reads one packet into buffer_ (from byte 0); returns its length, 0 when it failed or did
// not fit (then it is read and dropped, as the library does).
uint32_t PubSubClient::read_packet(uint8_t* len_len) {
  uint32_t len = 0;
  uint8_t b;
  if (!read_byte(&b)) return 0;
  buffer_[len++] = b;
  uint32_t rem = 0, mult = 1;
  do {
    if (len == 5) {  // a remaining length of more than 4 bytes: a broken stream
      state_ = MQTT_DISCONNECTED;
      client_->stop();
      return 0;
    }
    if (!read_byte(&b)) return 0;
    buffer_[len++] = b;
    rem += (b & 127u) * mult;
    mult *= 128;
  } while (b & 128);
  *len_len = static_cast<uint8_t>(len - 1);
  for (uint32_t i = 0; i < rem; ++i) {
    if (!read_byte(&b)) return 0;
    if (len < buffer_size_) buffer_[len] = b;
    ++len;
  }
  return len > buffer_size_ ? 0 : len;
}

bool PubSubClient::loop() {
  if (!connected()) return false;
  unsigned long t = millis();
  if (t - last_in_ > keepalive_s_ * 1000UL || t - last_out_ > keepalive_s_ * 1000UL) {
    if (ping_outstanding_) {
      state_ = MQTT_CONNECTION_TIMEOUT;
      client_->stop();
      return false;
    }
    uint8_t ping[2] = {kPingreq, 0};
    client_->write(ping, 2);
    last_out_ = t;
    last_in_ = t;
    ping_outstanding_ = true;
  }
  if (client_->available()) {
    uint8_t ll = 0;
    uint32_t len = read_packet(&ll);
    if (len > 0) {
      last_in_ = t;
      uint8_t type = buffer_[0] & 0xF0;
      if (type == kPublish && callback_) {
        uint32_t tl = (static_cast<uint32_t>(buffer_[ll + 1]) << 8) | buffer_[ll + 2];
        memmove(buffer_ + ll + 2, buffer_ + ll + 3, tl);  // the topic as a C string
        buffer_[ll + 2 + tl] = 0;
        char* topic = reinterpret_cast<char*>(buffer_ + ll + 2);
        if ((buffer_[0] & 0x06) == 0x02) {  // QoS 1: message id, then PUBACK
          uint16_t msg_id = static_cast<uint16_t>((buffer_[ll + 3 + tl] << 8) | buffer_[ll + 4 + tl]);
          callback_(topic, buffer_ + ll + 5 + tl, len - ll - 5 - tl);
          uint8_t ack[4] = {kPuback, 2, static_cast<uint8_t>(msg_id >> 8),
                            static_cast<uint8_t>(msg_id & 0xFF)};
          client_->write(ack, 4);
          last_out_ = t;
        } else {
          callback_(topic, buffer_ + ll + 3 + tl, len - ll - 3 - tl);
        }
      } else if (type == kPingreq) {
        uint8_t resp[2] = {kPingresp, 0};
        client_->write(resp, 2);
      } else if (type == kPingresp) {
        ping_outstanding_ = false;
      }
    } else if (!connected()) {
      return false;
    }
  }
  return true;
}

bool PubSubClient::publish(const char* topic, const uint8_t* payload, unsigned int len,
                           bool retained) {
  if (!connected()) return false;
  if (buffer_size_ < MQTT_MAX_HEADER_SIZE + 2 + strlen(topic) + len) return false;
  uint32_t at = put_string(topic, MQTT_MAX_HEADER_SIZE);
  memcpy(buffer_ + at, payload, len);
  at += len;
  return write_packet(static_cast<uint8_t>(kPublish | (retained ? 1 : 0)), at - MQTT_MAX_HEADER_SIZE);
}

bool PubSubClient::subscribe(const char* topic, uint8_t qos) {
  if (!connected()) return false;
  if (buffer_size_ < 9 + strlen(topic)) return false;
  uint32_t at = MQTT_MAX_HEADER_SIZE;
  if (++next_id_ == 0) next_id_ = 1;
  buffer_[at++] = static_cast<uint8_t>(next_id_ >> 8);
  buffer_[at++] = static_cast<uint8_t>(next_id_ & 0xFF);
  at = put_string(topic, at);
  buffer_[at++] = qos;
  return write_packet(kSubscribe, at - MQTT_MAX_HEADER_SIZE);
}

void PubSubClient::disconnect() {
  uint8_t d[2] = {kDisconnect, 0};
  client_->write(d, 2);
  state_ = MQTT_DISCONNECTED;
  client_->flush();
  client_->stop();
  last_in_ = last_out_ = millis();
}

bool PubSubClient::connected() {
  if (!client_->connected()) {
    if (state_ == MQTT_CONNECTED) {
      state_ = MQTT_CONNECTION_LOST;
      client_->flush();
      client_->stop();
    }
    return false;
  }
  return state_ == MQTT_CONNECTED;
}
