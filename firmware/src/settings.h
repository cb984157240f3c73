// Site settings (Wi-Fi, broker, rig id, OTA password) and the rig config, kept in LittleFS.
// Nothing secret is compiled in: settings come from `pio run -t uploadfs` or the serial console.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "codec.h"
#include "config.h"

struct Settings {
  char wifi_ssid[33] = "";
  char wifi_pass[65] = "";
  char broker_host[65] = "";
  unsigned broker_port = 1883;
  char mqtt_user[33] = "";
  char mqtt_pass[65] = "";
  char rig_id[33] = "rig1";
  char ota_pass[33] = "";  // empty: OTA off
  // The SHA-1 fingerprint of the broker's TLS certificate, as AA:BB:...: set, the rig speaks
  // TLS 1.2 to broker_port and connects only to a broker showing that certificate; empty:
  // plain MQTT.
  char broker_fp[60] = "";
};

constexpr const char* kSettingsPath = "/settings.json";
constexpr const char* kRigConfigPath = "/rig-config.json";

bool settings_mount();
// Loads /settings.json into `s` (missing file: defaults, false). Unknown keys are reported.
bool settings_load(Settings* s);
bool settings_save(const Settings& s);
// Sets one field by name from text; false with a reason for an unknown key or bad value.
bool settings_set(Settings* s, const char* key, const char* value, const char** why);
// One field as text, passwords as (set) / (empty); false with a reason for an unknown key.
bool settings_get(const Settings& s, const char* key, char* out, size_t cap, const char** why);
// Prints the settings, one `key value` line each, passwords masked.
void settings_print(const Settings& s);
// The broker_fp setting as 20 bytes; false when it is empty (plain MQTT).
bool settings_fingerprint(const Settings& s, uint8_t out[20]);

// The rig config (calibration): stored as the same JSON object get_config returns, in the
// EEPROM sector (outside the filesystem, so uploadfs keeps it) and in /rig-config.json, read
// back through the codec (validated like set_config). Missing or bad: defaults.
rigcore::Config rig_config_load(rigcore::Codec& codec);
bool rig_config_save(const char* json, size_t len);
