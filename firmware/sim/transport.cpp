// libmosquitto transport for rig-sim: topics arcscan/v1/<rig_id>/..., status retained with the
// `offline` last will, cmd subscribed at QoS 1, the rest published at QoS 0 like the device.
#include "transport.h"

#include <mosquitto.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>

#include "log.h"

namespace sim {

namespace {
constexpr const char* kOnline = "online";
constexpr const char* kOffline = "offline";
constexpr int kFlushPasses = 50;  // socket service passes to push queued messages out
// A broker that accepts the TCP connection and hangs up before any CONNACK this many times in
// a row, before rig-sim was ever let in, is not restarting: it does not speak to this client.
constexpr int kMaxHangups = 3;
}  // namespace

MqttTransport::MqttTransport(const char* host, int port, const char* rig_id, Handler& handler)
    : handler_(handler), port_(port) {
  snprintf(host_, sizeof(host_), "%s", host);
  snprintf(rig_id_, sizeof(rig_id_), "%s", rig_id);
  topic("cmd", cmd_topic_);
  mosquitto_lib_init();
  char client_id[64];
  snprintf(client_id, sizeof(client_id), "arcscan-rig-%s", rig_id_);
  mosq_ = mosquitto_new(client_id, true, this);
  if (!mosq_) return;
  mosquitto_int_option(mosq_, MOSQ_OPT_PROTOCOL_VERSION, MQTT_PROTOCOL_V311);
  // Without it each small ack waits for the broker's delayed TCP ACK (~40 ms, Nagle).
  mosquitto_int_option(mosq_, MOSQ_OPT_TCP_NODELAY, 1);
  char status[kTopicMax];
  topic("status", status);
  mosquitto_will_set(mosq_, status, static_cast<int>(strlen(kOffline)), kOffline, 1, true);
  mosquitto_connect_callback_set(mosq_, on_connect_cb);
  mosquitto_subscribe_callback_set(mosq_, on_subscribe_cb);
  mosquitto_message_callback_set(mosq_, on_message_cb);
  mosquitto_disconnect_callback_set(mosq_, on_disconnect_cb);
  mosquitto_publish_callback_set(mosq_, on_publish_cb);
  mosquitto_log_callback_set(mosq_, on_log_cb);
}

bool MqttTransport::set_login(const char* user, const char* pass, char* why, size_t why_len) {
  snprintf(user_, sizeof(user_), "%s", user);
  int rc = mosquitto_username_pw_set(mosq_, user, pass);
  if (rc != MOSQ_ERR_SUCCESS) {
    snprintf(why, why_len, "--username %s: %s", user, mosquitto_strerror(rc));
    return false;
  }
  return true;
}

bool MqttTransport::set_tls(const char* ca_file, char* why, size_t why_len) {
  int rc = mosquitto_tls_set(mosq_, ca_file, nullptr, nullptr, nullptr, nullptr);
  if (rc == MOSQ_ERR_INVAL) {  // libmosquitto opens the file here to check it
    snprintf(why, why_len, "--tls-ca %s: cannot read it", ca_file);
    return false;
  }
  // SSL_VERIFY_PEER, and "tlsv1.2" lets OpenSSL pick TLS 1.2 or later, never older.
  if (rc == MOSQ_ERR_SUCCESS) rc = mosquitto_tls_opts_set(mosq_, 1, "tlsv1.2", nullptr);
  if (rc == MOSQ_ERR_SUCCESS) rc = mosquitto_tls_insecure_set(mosq_, false);  // host name checked
  if (rc != MOSQ_ERR_SUCCESS) {
    snprintf(why, why_len, "--tls-ca %s: %s", ca_file, mosquitto_strerror(rc));
    return false;
  }
  tls_ = true;
  return true;
}

void MqttTransport::failed(int rc) {
  if (fatal_[0] || connected_) return;
  if (rc == MOSQ_ERR_TLS) {
    snprintf(fatal_, sizeof(fatal_), "TLS with the broker at %s:%d failed (%s); check --tls-ca",
             host_, port_, last_error_[0] ? last_error_ : mosquitto_strerror(rc));
  } else if (!ever_connected_ && (rc == MOSQ_ERR_CONN_LOST || rc == MOSQ_ERR_ERRNO ||
                                  rc == MOSQ_ERR_PROTOCOL) &&
             ++hangups_ >= kMaxHangups) {
    snprintf(fatal_, sizeof(fatal_), "the broker at %s:%d hung up %d times before answering "
             "CONNECT (%s)", host_, port_, hangups_,
             tls_ ? "is it an MQTT broker?" : "a TLS listener answers no plain client: give --tls-ca");
  }
}

MqttTransport::~MqttTransport() {
  if (mosq_) mosquitto_destroy(mosq_);
  mosquitto_lib_cleanup();
}

void MqttTransport::topic(const char* name, char* out) const {
  snprintf(out, kTopicMax, "arcscan/v1/%s/%s", rig_id_, name);
}

bool MqttTransport::connect() {
  int rc = mosquitto_connect(mosq_, host_, port_, kKeepaliveS);
  if (rc != MOSQ_ERR_SUCCESS) {
    log_debug("connect to %s:%d: %s", host_, port_, mosquitto_strerror(rc));
    if (rc == MOSQ_ERR_TLS) failed(rc);
    return false;
  }
  return true;
}

bool MqttTransport::reconnect() {
  int rc = mosquitto_reconnect(mosq_);
  if (rc != MOSQ_ERR_SUCCESS) {
    log_debug("reconnect to %s:%d: %s", host_, port_, mosquitto_strerror(rc));
    if (rc == MOSQ_ERR_TLS) failed(rc);
    return false;
  }
  return true;
}

bool MqttTransport::service(int timeout_ms) {
  int rc = mosquitto_loop(mosq_, timeout_ms, 1);
  if (rc != MOSQ_ERR_SUCCESS) {
    if (connected_) log_info("connection lost: %s", mosquitto_strerror(rc));
    else log_debug("connection closed before it was up: %s", mosquitto_strerror(rc));
    failed(rc);
    connected_ = false;
    return false;
  }
  return true;
}

void MqttTransport::drop() {
  // Send what is already queued (the ack of the command that triggered the fault) first.
  for (int i = 0; i < kFlushPasses && mosquitto_want_write(mosq_); ++i) mosquitto_loop(mosq_, 1, 1);
  int fd = mosquitto_socket(mosq_);
  if (fd >= 0) ::shutdown(fd, SHUT_RDWR);
  // Let libmosquitto notice the dead socket now, so nothing is sent on it later.
  mosquitto_loop(mosq_, 0, 1);
  connected_ = false;
}

void MqttTransport::shutdown() {
  if (connected_) {
    char status[kTopicMax];
    topic("status", status);
    offline_mid_ = -1;
    offline_acked_ = false;
    mosquitto_publish(mosq_, &offline_mid_, status, static_cast<int>(strlen(kOffline)), kOffline,
                      1, true);
    // QoS 1: service the socket until the broker acknowledges it (bounded).
    for (int i = 0; i < kFlushPasses && !offline_acked_; ++i) mosquitto_loop(mosq_, 10, 1);
    connected_ = false;
    mosquitto_disconnect(mosq_);
    mosquitto_loop(mosq_, 10, 1);
  }
  connected_ = false;
}

void MqttTransport::publish(rigcore::Topic t, const char* payload, size_t len) {
  if (!connected_) return;  // like the device: what happens while away is not queued
  static const char* const kNames[] = {"ack", "event", "state"};
  char name[kTopicMax];
  topic(kNames[static_cast<int>(t)], name);
  bool retain = t == rigcore::Topic::kState;
  int rc = mosquitto_publish(mosq_, nullptr, name, static_cast<int>(len), payload, 0, retain);
  if (rc != MOSQ_ERR_SUCCESS) log_debug("publish %s: %s", name, mosquitto_strerror(rc));
  log_debug("-> %s %.*s", name, static_cast<int>(len), payload);
}

void MqttTransport::on_connect_cb(struct mosquitto* m, void* self, int rc) {
  auto* t = static_cast<MqttTransport*>(self);
  if (rc != 0) {
    // Retrying with the same credentials would be refused again: say so once, and stop.
    if (t->user_[0]) {
      snprintf(t->fatal_, sizeof(t->fatal_), "the broker at %s:%d refused the login as %s: %s",
               t->host_, t->port_, t->user_, mosquitto_connack_string(rc));
    } else {
      snprintf(t->fatal_, sizeof(t->fatal_), "the broker at %s:%d refused the connection "
               "(no --username given): %s", t->host_, t->port_, mosquitto_connack_string(rc));
    }
    return;
  }
  t->ever_connected_ = true;
  t->hangups_ = 0;
  mosquitto_subscribe(m, nullptr, t->cmd_topic_, 1);
}

void MqttTransport::on_subscribe_cb(struct mosquitto* m, void* self, int, int qos_count,
                                    const int* granted) {
  auto* t = static_cast<MqttTransport*>(self);
  log_debug("subscribed to %s: granted %d", t->cmd_topic_, qos_count > 0 ? granted[0] : -1);
  if (qos_count < 1 || granted[0] >= 0x80) {  // 0x80: the broker's ACL refused it
    snprintf(t->fatal_, sizeof(t->fatal_), "the broker at %s:%d refused the subscription to %s "
             "(its ACL: is user %s rig %s?)", t->host_, t->port_, t->cmd_topic_,
             t->user_[0] ? t->user_ : "(none)", t->rig_id_);
    mosquitto_disconnect(m);
    return;
  }
  t->connected_ = true;
  char status[kTopicMax];
  t->topic("status", status);
  mosquitto_publish(m, nullptr, status, static_cast<int>(strlen(kOnline)), kOnline, 1, true);
  t->handler_.on_ready();
}

void MqttTransport::on_message_cb(struct mosquitto*, void* self,
                                  const struct mosquitto_message* msg) {
  auto* t = static_cast<MqttTransport*>(self);
  if (strcmp(msg->topic, t->cmd_topic_) != 0) return;
  log_debug("<- %s %.*s", msg->topic, msg->payloadlen, static_cast<const char*>(msg->payload));
  t->handler_.on_command(static_cast<const char*>(msg->payload),
                         static_cast<size_t>(msg->payloadlen));
}

void MqttTransport::on_publish_cb(struct mosquitto*, void* self, int mid) {
  auto* t = static_cast<MqttTransport*>(self);
  if (mid == t->offline_mid_) t->offline_acked_ = true;
}

void MqttTransport::on_log_cb(struct mosquitto*, void* self, int level, const char* text) {
  auto* t = static_cast<MqttTransport*>(self);
  if (level == MOSQ_LOG_ERR) snprintf(t->last_error_, sizeof(t->last_error_), "%s", text);
  log_debug("libmosquitto: %s", text);
}

void MqttTransport::on_disconnect_cb(struct mosquitto*, void* self, int rc) {
  auto* t = static_cast<MqttTransport*>(self);
  if (t->connected_) log_info("disconnected (%s)", rc == 0 ? "clean" : "lost");
  t->connected_ = false;
}

}  // namespace sim
