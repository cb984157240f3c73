// Console commands: help, status, home, jog, show, get, set, save, reboot. Replies are one
// line `ok ...` / `error: ...`, or several lines ending with `ok`.
#include "console.h"

#include <Arduino.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

namespace {

const char* link_word(LinkStatus::State s) {
  switch (s) {
    case LinkStatus::kNotSet:
      return "not configured";
    case LinkStatus::kDown:
      return "down";
    case LinkStatus::kTrying:
      return "associating";
    case LinkStatus::kUp:
      return "connected";
  }
  return "?";
}

// Splits off the next space-separated word; the rest stays in *s.
char* next_word(char** s) {
  while (**s == ' ') ++*s;
  if (**s == '\0') return nullptr;
  char* w = *s;
  while (**s && **s != ' ') ++*s;
  if (**s) *(*s)++ = '\0';
  return w;
}

}  // namespace

void Console::step(uint32_t now_ms) {
  while (Serial.available() > 0) {
    char c = static_cast<char>(Serial.read());
    if (c != '\n' && c != '\r') {
      if (len_ < kLineMax) {
        line_[len_++] = c;
      } else {
        too_long_ = true;
      }
      continue;
    }
    if (too_long_) {
      Serial.printf("error: line too long (at most %u chars)\n", static_cast<unsigned>(kLineMax));
    } else if (len_ > 0) {
      line_[len_] = '\0';
      run_line(line_, now_ms);
    }
    len_ = 0;
    too_long_ = false;
  }
}

void Console::run_line(char* line, uint32_t now_ms) {
  char* rest = line;
  char* cmd = next_word(&rest);
  if (!cmd) return;  // a blank line does nothing
  bool moving = rig_.axes_moving();
  if (strcmp(cmd, "help") == 0) {
    Serial.println("status                 endstop, e-stop, mode, angles, homed, Wi-Fi, MQTT");
    Serial.println("home                   home the arc (the table goes to table_min)");
    Serial.println("jog arc|table DEG      move one axis by DEG (unhomed: the arc at most 10)");
    Serial.println("show                   the settings, passwords masked");
    Serial.println("get KEY | set KEY VALUE  wifi_ssid wifi_pass broker_host broker_port");
    Serial.println("                       mqtt_user mqtt_pass rig_id ota_pass");
    Serial.println("                       broker_fp (the broker certificate's SHA-1: TLS)");
    Serial.println("save                   store the settings (then reboot to apply)");
    Serial.println("reboot                 restart the board");
    Serial.println("ok");
  } else if (strcmp(cmd, "status") == 0) {
    status();
  } else if (strcmp(cmd, "home") == 0) {
    rig_command(rigcore::Op::kHome, now_ms);
  } else if (strcmp(cmd, "jog") == 0) {
    char* axis = next_word(&rest);
    char* deg = next_word(&rest);
    jog(axis, deg, now_ms);
  } else if (strcmp(cmd, "show") == 0) {
    settings_print(settings_);
    Serial.println("ok");
  } else if (strcmp(cmd, "get") == 0) {
    char* key = next_word(&rest);
    char value[80];
    const char* why = nullptr;
    if (!key) {
      Serial.println("error: get needs a KEY");
    } else if (settings_get(settings_, key, value, sizeof(value), &why)) {
      Serial.printf("ok %s\n", value);
    } else {
      Serial.printf("error: %s\n", why);
    }
  } else if (strcmp(cmd, "set") == 0) {
    char* key = next_word(&rest);
    const char* why = nullptr;
    if (!key) {
      Serial.println("error: set needs a KEY and a VALUE");
    } else if (settings_set(&settings_, key, rest, &why)) {
      Serial.printf("ok %s (save, then reboot to apply)\n", key);
    } else {
      Serial.printf("error: %s\n", why);
    }
  } else if (strcmp(cmd, "save") == 0) {
    // A flash write stalls the CPU for tens of milliseconds: never while an axis moves.
    if (moving) {
      Serial.println("error: busy: save refused while an axis moves");
    } else {
      Serial.println(settings_save(settings_) ? "ok saved" : "error: cannot write the settings file");
    }
  } else if (strcmp(cmd, "reboot") == 0) {
    if (moving) {
      Serial.println("error: busy: reboot refused while an axis moves");
    } else {
      Serial.println("ok rebooting");
      Serial.flush();
      ESP.restart();
    }
  } else {
    Serial.printf("error: unknown command '%s' (help lists them)\n", cmd);
  }
}

void Console::status() {
  LinkStatus l = link_();
  Serial.printf("mode: %s\n", rigcore::mode_name(rig_.mode()));
  Serial.printf("homed: %s\n", rig_.homed() ? "yes" : "no");
  char a[16], t[16];
  rigcore::Text ta(a, sizeof(a)), tt(t, sizeof(t));
  ta.num(rig_.arc_position());
  tt.num(rig_.table_position());
  Serial.printf("arc: %s deg\n", a);
  Serial.printf("table: %s deg\n", t);
  Serial.printf("endstop: %s\n", inputs_.endstop() ? "pressed" : "open");
  Serial.printf("estop: %s\n", inputs_.estop_switch() ? "pressed" : "released");
  if (l.wifi == LinkStatus::kUp) {
    Serial.printf("wifi: connected to %s, rssi %d dBm\n", settings_.wifi_ssid, static_cast<int>(l.rssi));
  } else {
    Serial.printf("wifi: %s\n", link_word(l.wifi));
  }
  if (l.mqtt == LinkStatus::kUp) {
    Serial.printf("mqtt: connected to %s:%u as %s\n", settings_.broker_host, settings_.broker_port,
                  settings_.rig_id);
  } else {
    Serial.printf("mqtt: %s (state %d)\n", link_word(l.mqtt), l.mqtt_state);
  }
  Serial.printf("messages dropped: %u (socket full: %u)\n", static_cast<unsigned>(l.dropped),
                static_cast<unsigned>(l.refused_writes));
  Serial.println("ok");
}

void Console::rig_command(rigcore::Op op, uint32_t now_ms) {
  rigcore::Command c;
  memset(&c, 0, sizeof(c));
  strcpy(c.id, "console");
  c.op = op;
  char buf[rigcore::kMsgMax];
  rigcore::Text msg(buf, sizeof(buf));
  rigcore::Err e = rig_.execute(c, now_ms, msg);
  rig_.flush(now_ms);
  if (e == rigcore::Err::kOk) {
    Serial.println("ok homing");
  } else {
    Serial.printf("error: %s %s\n", rigcore::err_name(e), msg.c_str());
  }
}

void Console::jog(const char* axis, const char* deg, uint32_t now_ms) {
  bool arc = axis && strcmp(axis, "arc") == 0;
  if (!axis || (!arc && strcmp(axis, "table") != 0) || !deg) {
    Serial.println("error: usage: jog arc|table DEG");
    return;
  }
  char* end = nullptr;
  double d = strtod(deg, &end);
  if (end == deg || *end != '\0' || !isfinite(d)) {
    Serial.printf("error: jog: '%s' is not a number of degrees\n", deg);
    return;
  }
  char buf[rigcore::kMsgMax];
  rigcore::Text msg(buf, sizeof(buf));
  rigcore::Err e = rig_.jog(arc, static_cast<float>(d), now_ms, msg);
  rig_.flush(now_ms);
  if (e == rigcore::Err::kOk) {
    Serial.printf("ok jog %s %s\n", axis, deg);
  } else {
    Serial.printf("error: %s %s\n", rigcore::err_name(e), msg.c_str());
  }
}
