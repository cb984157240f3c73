// rig-sim's MQTT side: a libmosquitto client that carries rigcore's messages on the protocol's
// topics with the device's QoS, retain and last will. It never interprets a payload.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "hal.h"

struct mosquitto;
struct mosquitto_message;

namespace sim {

constexpr int kKeepaliveS = 10;
constexpr size_t kTopicMax = 64;

class MqttTransport : public rigcore::Sink {
 public:
  // Called for every cmd payload, and once per (re)connect after the cmd subscription holds.
  struct Handler {
    virtual ~Handler() = default;
    virtual void on_command(const char* payload, size_t len) = 0;
    virtual void on_ready() = 0;
  };

  MqttTransport(const char* host, int port, const char* rig_id, Handler& handler);
  ~MqttTransport();
  bool ok() const { return mosq_ != nullptr; }

  // Before connect(): log in as `user` (`pass` may be null), and speak TLS 1.2 or later,
  // trusting `ca_file` and checking the broker's host name. False with the reason in `why`.
  bool set_login(const char* user, const char* pass, char* why, size_t why_len);
  bool set_tls(const char* ca_file, char* why, size_t why_len);
  // Non-empty once a connection attempt failed in a way no retry mends: the broker refused
  // the login (CONNACK), the TLS handshake failed, or the broker hung up on every CONNECT
  // before it answered (a TLS listener spoken to in plain MQTT).
  const char* fatal() const { return fatal_; }

  // Starts connecting (non-blocking); false with errno-style reason logged when it cannot.
  bool connect();
  // Services the socket for at most timeout_ms. False when the connection is down.
  bool service(int timeout_ms);
  bool connected() const { return connected_; }
  // Drops the TCP connection without a DISCONNECT, so the broker publishes the last will.
  void drop();
  bool reconnect();
  // Publishes `offline` (retained) and disconnects cleanly.
  void shutdown();

  void publish(rigcore::Topic topic, const char* payload, size_t len) override;

 private:
  static void on_connect_cb(struct mosquitto*, void* self, int rc);
  static void on_subscribe_cb(struct mosquitto*, void* self, int mid, int qos_count,
                              const int* granted);
  static void on_message_cb(struct mosquitto*, void* self, const struct mosquitto_message* msg);
  static void on_disconnect_cb(struct mosquitto*, void* self, int rc);
  static void on_publish_cb(struct mosquitto*, void* self, int mid);
  static void on_log_cb(struct mosquitto*, void* self, int level, const char* text);
  void failed(int rc);
  void topic(const char* name, char* out) const;

  struct mosquitto* mosq_ = nullptr;
  Handler& handler_;
  char host_[128];
  int port_;
  char rig_id_[33];
  char cmd_topic_[kTopicMax];
  bool connected_ = false;
  int offline_mid_ = -1;
  bool offline_acked_ = false;
  char user_[65] = "";
  bool tls_ = false;
  bool ever_connected_ = false;  // a CONNACK that accepted us has come, once
  int hangups_ = 0;              // connections closed before any CONNACK, in a row
  char last_error_[160] = "";    // libmosquitto's last error line (OpenSSL's reason)
  char fatal_[512] = "";
};

}  // namespace sim
