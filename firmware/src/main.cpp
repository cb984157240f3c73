// The rig firmware: rigcore wired to the board, Wi-Fi, MQTT (PubSubClient, plain or over
// BearSSL TLS when broker_fp is set), OTA and a serial console. Thin by design: every decision that a test would want to check lives in rigcore.
// Motion never waits for the network: step pulses come from the timer interrupt, nothing that
// can block (reconnect, WiFi.begin, flash write, OTA) runs while an axis moves, and a message
// goes out only when the socket takes it whole.
#include <Arduino.h>
#include <ArduinoOTA.h>
#include <ESP8266WiFi.h>
#include <PubSubClient.h>
#include <WiFiClientSecureBearSSL.h>
#include <core_esp8266_waveform.h>

#include "adapters.h"
#include "board.h"
#include "console.h"
#include "dispatch.h"
#include "link.h"
#include "motion.h"
#include "rig.h"
#include "settings.h"
#include "stepgen.h"

namespace {

Settings g_settings;
WiFiClient g_tcp;
WholePacketClient g_link(g_tcp, board::kTcpTimeoutMs);
// TLS (broker_fp set): BearSSL pins the broker's certificate by its SHA-1 fingerprint, so it
// needs neither a CA nor the time of day. Its handshake runs inside connect(), which is only
// tried while no axis moves, as the plain connect is.
BearSSL::WiFiClientSecure g_tls;
WholePacketLink<BearSSL::WiFiClientSecure> g_tls_link(g_tls, board::kTcpTimeoutMs);
bool g_use_tls = false;
PubSubClient g_mqtt(g_link);

char g_topic_cmd[64], g_topic_ack[64], g_topic_event[64], g_topic_state[64], g_topic_status[64];

// The latest state that could not go out (socket full or link down): sent as soon as the link
// takes it, so the retained state catches up after a stall. Events and acks are not kept:
// the state says where the rig is, and the host resends a command whose ack it missed.
char g_pending_state[rigcore::kOutMax];
size_t g_pending_len = 0;
uint32_t g_dropped = 0;

bool publish_now(rigcore::Topic t, const char* payload, size_t len) {
  const char* topic = t == rigcore::Topic::kAck     ? g_topic_ack
                      : t == rigcore::Topic::kEvent ? g_topic_event
                                                    : g_topic_state;
  return g_mqtt.connected() &&
         g_mqtt.publish(topic, reinterpret_cast<const uint8_t*>(payload),
                        static_cast<unsigned>(len), t == rigcore::Topic::kState);
}

class MqttSink : public rigcore::Sink {
 public:
  void publish(rigcore::Topic t, const char* payload, size_t len) override {
    if (publish_now(t, payload, len)) {
      if (t == rigcore::Topic::kState) g_pending_len = 0;
      return;
    }
    if (t != rigcore::Topic::kState) {
      ++g_dropped;
      return;
    }
    g_pending_len = len < sizeof(g_pending_state) ? len : 0;
    memcpy(g_pending_state, payload, g_pending_len);
  }
};

rigcore::StepGen g_steps;
StepperAxis g_arc(g_steps);
ServoPin g_servo_pin;
rigcore::ServoAxis g_table(g_servo_pin);
BoardInputs g_inputs;
MqttSink g_sink;
rigcore::Rig g_rig(g_arc, g_table, g_inputs, g_sink);
rigcore::Dispatcher g_dispatch(g_rig, g_sink);
rigcore::Codec g_config_codec;

// PubSubClient reuses its buffer for our replies: the payload is copied out before anything
// is published (the dispatcher's codec copies again, which costs nothing to rely on twice).
char g_payload[rigcore::kMaxPayload + 1];

uint32_t g_wifi_next_ms = 0, g_wifi_backoff_ms = board::kBackoffFirstMs, g_wifi_begin_ms = 0;
bool g_wifi_associating = false;
uint32_t g_mqtt_next_ms = 0, g_mqtt_backoff_ms = board::kBackoffFirstMs;
uint32_t g_rssi_ms = 0;
rigcore::Config g_saved_config;
bool g_ota_running = false;

// The timer interrupt (the core's waveform NMI, which the Servo library shares): one tick of
// the step generator, then the pins. Everything it runs is inline or in IRAM (digitalWrite).
// The core calls it on every timer1 interrupt, the servo's pulse edges included, not only when
// the cycles it returned have passed: each tick is due on the cycle counter, on a fixed grid.
constexpr uint32_t kTickCycles = microsecondsToClockCycles(rigcore::kStepTickUs);
constexpr int32_t kTickEarlyCycles = microsecondsToClockCycles(1) / 2;  // counts as on time
uint32_t g_tick_due_ccy = 0;

IRAM_ATTR uint32_t step_isr() {
  int32_t wait = static_cast<int32_t>(g_tick_due_ccy - esp_get_cycle_count());
  if (wait > kTickEarlyCycles) return static_cast<uint32_t>(wait);  // another waveform's edge
  uint8_t out = g_steps.tick();
  if (out & rigcore::kStepFall) digitalWrite(board::kPinStep, LOW);
  if (out & rigcore::kDirChange) digitalWrite(board::kPinDir, g_steps.forward() ? HIGH : LOW);
  if (out & rigcore::kStepRise) digitalWrite(board::kPinStep, HIGH);
  g_tick_due_ccy += kTickCycles;
  wait = static_cast<int32_t>(g_tick_due_ccy - esp_get_cycle_count());
  if (wait <= 0) {  // a whole tick late: carry on from now rather than catch up in a burst
    g_tick_due_ccy = esp_get_cycle_count() + kTickCycles;
    wait = static_cast<int32_t>(kTickCycles);
  }
  return static_cast<uint32_t>(wait);
}
static_assert(rigcore::kStepTickUs >= board::kDriverMinPulseUs, "step pulse too short");

void on_message(char* topic, uint8_t* payload, unsigned int len) {
  if (strcmp(topic, g_topic_cmd) != 0) return;
  size_t n = len <= rigcore::kMaxPayload ? len : 0;  // oversize: refused on length alone
  memcpy(g_payload, payload, n);
  g_dispatch.handle(g_payload, len, millis());
}

void make_topics() {
  const char* id = g_settings.rig_id;
  snprintf(g_topic_cmd, sizeof(g_topic_cmd), "arcscan/v1/%s/cmd", id);
  snprintf(g_topic_ack, sizeof(g_topic_ack), "arcscan/v1/%s/ack", id);
  snprintf(g_topic_event, sizeof(g_topic_event), "arcscan/v1/%s/event", id);
  snprintf(g_topic_state, sizeof(g_topic_state), "arcscan/v1/%s/state", id);
  snprintf(g_topic_status, sizeof(g_topic_status), "arcscan/v1/%s/status", id);
}

uint32_t next_backoff(uint32_t ms) { return ms * 2 > board::kBackoffMaxMs ? board::kBackoffMaxMs : ms * 2; }
bool due(uint32_t now, uint32_t at) { return static_cast<int32_t>(now - at) >= 0; }

// Wi-Fi: one WiFi.begin() at a time (a second one restarts the association, so a retry period
// shorter than association would never connect), never while an axis moves, backoff between.
void wifi_step(uint32_t now) {
  wl_status_t st = WiFi.status();
  if (st == WL_CONNECTED) {
    g_wifi_associating = false;
    g_wifi_backoff_ms = board::kBackoffFirstMs;
    return;
  }
  if (g_settings.wifi_ssid[0] == '\0') return;
  if (g_wifi_associating) {
    bool failed = st == WL_NO_SSID_AVAIL || st == WL_CONNECT_FAILED || st == WL_WRONG_PASSWORD;
    if (!failed && now - g_wifi_begin_ms < board::kWifiAssocTimeoutMs) return;
    g_wifi_associating = false;
    g_wifi_next_ms = now + g_wifi_backoff_ms;
    g_wifi_backoff_ms = next_backoff(g_wifi_backoff_ms);
    return;
  }
  if (g_rig.axes_moving() || !due(now, g_wifi_next_ms)) return;
  WiFi.begin(g_settings.wifi_ssid, g_settings.wifi_pass);
  g_wifi_associating = true;
  g_wifi_begin_ms = now;
}

// MQTT: connect() waits for the TCP handshake and CONNACK, so it is only tried while no axis
// moves; loop() never waits (the link offers it whole packets only).
void mqtt_step(uint32_t now) {
  if (g_mqtt.connected()) {
    g_mqtt.loop();
    if (g_pending_len && publish_now(rigcore::Topic::kState, g_pending_state, g_pending_len)) {
      g_pending_len = 0;
    }
    return;
  }
  if (WiFi.status() != WL_CONNECTED || g_settings.broker_host[0] == '\0') return;
  if (g_rig.axes_moving() || !due(now, g_mqtt_next_ms)) return;
  char client_id[48];
  snprintf(client_id, sizeof(client_id), "arcscan-rig-%s", g_settings.rig_id);
  const char* user = g_settings.mqtt_user[0] ? g_settings.mqtt_user : nullptr;
  const char* pass = g_settings.mqtt_pass[0] ? g_settings.mqtt_pass : nullptr;
  if (g_mqtt.connect(client_id, user, pass, g_topic_status, 1, true, "offline")) {
    g_mqtt_backoff_ms = board::kBackoffFirstMs;
    g_mqtt.subscribe(g_topic_cmd, 1);
    g_mqtt.publish(g_topic_status, "online", true);
    g_pending_len = 0;  // on_connect publishes the state as it is now
    g_rig.on_connect(millis());
  } else {
    if (g_use_tls) {
      char why[80];
      int code = g_tls.getLastSSLError(why, sizeof(why));
      if (code != 0) {
        Serial.printf("# mqtt: TLS with %s:%u failed (%d %s); check broker_fp\n",
                      g_settings.broker_host, g_settings.broker_port, code, why);
      }
    }
    g_mqtt_next_ms = millis() + g_mqtt_backoff_ms;
    g_mqtt_backoff_ms = next_backoff(g_mqtt_backoff_ms);
  }
}

// A set_config that took effect is stored; never while moving (flash writes stall the loop),
// and set_config is refused while moving anyway.
void persist_config() {
  if (g_rig.axes_moving()) return;
  if (memcmp(&g_saved_config, &g_rig.config(), sizeof(g_saved_config)) == 0) return;
  static char buf[rigcore::kMaxPayload + 1];
  rigcore::Text t(buf, sizeof(buf));
  g_rig.write_config(t);
  if (!t.overflow() && rig_config_save(t.c_str(), t.size())) g_saved_config = g_rig.config();
}

void halt_for_ota() {
  rigcore::Command estop;
  memset(&estop, 0, sizeof(estop));
  strcpy(estop.id, "ota");
  estop.op = rigcore::Op::kEstop;
  char msg_buf[rigcore::kMsgMax];
  rigcore::Text msg(msg_buf, sizeof(msg_buf));
  g_rig.execute(estop, millis(), msg);
  g_rig.flush(millis());
}

void ota_begin() {
  if (g_settings.ota_pass[0] == '\0') return;  // no password, no OTA
  ArduinoOTA.setHostname(g_settings.rig_id);
  ArduinoOTA.setPassword(g_settings.ota_pass);
  ArduinoOTA.onStart([] {
    g_ota_running = true;
    halt_for_ota();  // motion stops before the flash is touched; the rig comes back unhomed
  });
  ArduinoOTA.onError([](ota_error_t) { g_ota_running = false; });
  ArduinoOTA.begin();
}

LinkStatus link_status() {
  LinkStatus s;
  s.wifi = WiFi.status() == WL_CONNECTED ? LinkStatus::kUp
           : g_settings.wifi_ssid[0] == '\0' ? LinkStatus::kNotSet
           : g_wifi_associating ? LinkStatus::kTrying
                                : LinkStatus::kDown;
  s.rssi = s.wifi == LinkStatus::kUp ? WiFi.RSSI() : 0;
  s.mqtt = g_mqtt.connected() ? LinkStatus::kUp
           : g_settings.broker_host[0] == '\0' ? LinkStatus::kNotSet
                                                : LinkStatus::kDown;
  s.mqtt_state = g_mqtt.state();
  s.dropped = g_dropped;
  s.refused_writes = g_use_tls ? g_tls_link.refused() : g_link.refused();
  return s;
}

Console g_console(g_settings, g_rig, g_inputs, link_status);

}  // namespace

void setup() {
  Serial.begin(board::kSerialBaud);
  g_inputs.begin();
  g_arc.begin();
  if (!settings_mount()) Serial.println("# LittleFS: cannot mount; settings from the console only");
  if (!settings_load(&g_settings)) Serial.println("# settings: none stored; use the console (help)");
  make_topics();
  rigcore::Config cfg = rig_config_load(g_config_codec);
  g_saved_config = cfg;
  // Servo::writeMicroseconds clamps to the attach() range, so attach with the widest range a
  // config may ask for; rigcore clamps each pulse to the configured calibration itself, and a
  // set_config of servo_min_us/servo_max_us then needs no re-attach. The first pulse is the
  // parked one rigcore sends at once (table 0), so the servo never jumps to mid-travel.
  g_servo_pin.begin(static_cast<uint16_t>(rigcore::kConfigKeys[rigcore::kServoMinUs].min),
                    static_cast<uint16_t>(rigcore::kConfigKeys[rigcore::kServoMaxUs].max),
                    rigcore::servo_pulse_us(cfg, g_table.position()));
  g_rig.begin(cfg, millis());
  g_tick_due_ccy = esp_get_cycle_count() + kTickCycles;
  setTimer1Callback(step_isr);

  WiFi.mode(WIFI_STA);
  WiFi.setAutoReconnect(false);  // we reconnect ourselves, with backoff
  WiFi.persistent(false);        // credentials live in our settings file only
  // Small acks must leave at once: with Nagle's algorithm each one waits for the broker's
  // delayed TCP ACK (~40 ms), which is most of a command's round trip. WiFiClient::setNoDelay()
  // only acts on an open connection, and connect() applies this default to each new one.
  WiFiClient::setDefaultNoDelay(true);
  uint8_t fingerprint[20];
  if (settings_fingerprint(g_settings, fingerprint)) {
    g_tls.setFingerprint(fingerprint);
    g_tls.setSSLVersion(BR_TLS12, BR_TLS12);  // BearSSL's newest; nothing older
    g_mqtt.setClient(g_tls_link);
    g_use_tls = true;
  }
  g_mqtt.setBufferSize(board::kMqttBuffer);
  g_mqtt.setKeepAlive(board::kMqttKeepaliveS);
  g_mqtt.setSocketTimeout(board::kMqttSocketTimeoutS);
  g_mqtt.setServer(g_settings.broker_host, static_cast<uint16_t>(g_settings.broker_port));
  g_mqtt.setCallback(on_message);
  ota_begin();
  Serial.printf("# arcscan rig %s ready (mqtt %s); help lists the console commands\n",
                rigcore::kFirmwareVersion, g_use_tls ? "over TLS, broker_fp pinned" : "plain");
}

void loop() {
  uint32_t now = millis();
  g_rig.loop(now);
  if (g_ota_running) {
    ArduinoOTA.handle();
    return;
  }
  g_console.step(now);
  wifi_step(now);
  mqtt_step(now);
  if (g_settings.ota_pass[0] && !g_rig.axes_moving()) ArduinoOTA.handle();
  if (due(now, g_rssi_ms)) {
    g_rssi_ms = now + board::kRssiPeriodMs;
    g_rig.set_rssi(WiFi.status() == WL_CONNECTED ? WiFi.RSSI() : 0);
  }
  persist_config();
}
