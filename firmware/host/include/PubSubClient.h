// Stand-in for PubSubClient 2.8: the same API and the same waiting behaviour (connect waits
// for CONNACK and readPacket for each byte up to the socket timeout; one write() per packet;
// keepalive pings from loop()), speaking MQTT 3.1.1 through whatever Client it is given.
#pragma once

#include "Arduino.h"
#include "Client.h"

#define MQTT_VERSION 4
#define MQTT_MAX_HEADER_SIZE 5
#define MQTT_CONNECTION_TIMEOUT -4
#define MQTT_CONNECTION_LOST -3
#define MQTT_CONNECT_FAILED -2
#define MQTT_DISCONNECTED -1
#define MQTT_CONNECTED 0

typedef void (*MqttCallback)(char*, uint8_t*, unsigned int);

class PubSubClient {
 public:
  explicit PubSubClient(Client& client) : client_(&client) {}
  PubSubClient& setClient(Client& client) {
    client_ = &client;
    return *this;
  }
  ~PubSubClient() { free(buffer_); }
  PubSubClient& setServer(const char* domain, uint16_t port) {
    domain_ = domain;
    port_ = port;
    return *this;
  }
  PubSubClient& setCallback(MqttCallback cb) {
    callback_ = cb;
    return *this;
  }
  PubSubClient& setKeepAlive(uint16_t s) {
    keepalive_s_ = s;
    return *this;
  }
  PubSubClient& setSocketTimeout(uint16_t s) {
    socket_timeout_s_ = s;
    return *this;
  }
  bool setBufferSize(uint16_t size);
  uint16_t getBufferSize() const { return buffer_size_; }

  bool connect(const char* id, const char* user, const char* pass, const char* will_topic,
               uint8_t will_qos, bool will_retain, const char* will_message);
  void disconnect();
  bool publish(const char* topic, const uint8_t* payload, unsigned int len, bool retained);
  bool publish(const char* topic, const char* payload, bool retained) {
    return publish(topic, reinterpret_cast<const uint8_t*>(payload),
                   static_cast<unsigned>(strlen(payload)), retained);
  }
  bool subscribe(const char* topic, uint8_t qos);
  bool loop();
  bool connected();
  int state() const { return state_; }

 private:
  bool read_byte(uint8_t* out);
  uint32_t read_packet(uint8_t* len_len);
  bool write_packet(uint8_t header, uint32_t body_len);
  uint32_t put_string(const char* s, uint32_t at);

  Client* client_;
  const char* domain_ = nullptr;
  uint16_t port_ = 0;
  MqttCallback callback_ = nullptr;
  uint16_t keepalive_s_ = 15;
  uint16_t socket_timeout_s_ = 15;
  uint8_t* buffer_ = nullptr;
  uint16_t buffer_size_ = 0;
  uint16_t next_id_ = 1;
  unsigned long last_in_ = 0;
  unsigned long last_out_ = 0;
  bool ping_outstanding_ = false;
  int state_ = MQTT_DISCONNECTED;
};
