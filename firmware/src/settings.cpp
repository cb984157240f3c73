// Storage for settings and the rig config. Files are written to a temporary name and renamed
// over the old one (LittleFS renames atomically), so a power cut leaves the old file or the new
// one, never none. The rig config (the calibration) also lives in the EEPROM sector, outside
// the filesystem, so `pio run -t uploadfs` (which rewrites the whole filesystem) keeps it.
// Never logs a password.
#include "settings.h"

#include <Arduino.h>
#include <EEPROM.h>
#include <LittleFS.h>
#include <string.h>

#include "json.h"

namespace {

constexpr size_t kFileMax = 768;

struct Field {
  const char* name;
  char* text;       // string field, or nullptr
  size_t cap;
  unsigned* number;  // numeric field, or nullptr
  bool secret;
};

size_t fields(Settings* s, Field* out) {
  Field f[] = {
      {"wifi_ssid", s->wifi_ssid, sizeof(s->wifi_ssid), nullptr, false},
      {"wifi_pass", s->wifi_pass, sizeof(s->wifi_pass), nullptr, true},
      {"broker_host", s->broker_host, sizeof(s->broker_host), nullptr, false},
      {"broker_port", nullptr, 0, &s->broker_port, false},
      {"mqtt_user", s->mqtt_user, sizeof(s->mqtt_user), nullptr, false},
      {"mqtt_pass", s->mqtt_pass, sizeof(s->mqtt_pass), nullptr, true},
      {"rig_id", s->rig_id, sizeof(s->rig_id), nullptr, false},
      {"ota_pass", s->ota_pass, sizeof(s->ota_pass), nullptr, true},
      {"broker_fp", s->broker_fp, sizeof(s->broker_fp), nullptr, false},
  };
  memcpy(out, f, sizeof(f));
  return sizeof(f) / sizeof(f[0]);
}
constexpr size_t kFields = 9;

constexpr const char* kKeys =
    "unknown key (wifi_ssid wifi_pass broker_host broker_port mqtt_user mqtt_pass rig_id "
    "ota_pass broker_fp)";
constexpr size_t kFingerprintBytes = 20;

int hex_digit(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

// 20 bytes as 40 hex digits, each pair optionally followed by ':' or ' ' (the forms openssl and
// the core's setFingerprint(const char*) print and take). False for anything else.
bool parse_fingerprint(const char* text, uint8_t out[kFingerprintBytes]) {
  size_t n = 0;
  const char* p = text;
  while (*p && n < kFingerprintBytes) {
    int hi = hex_digit(p[0]);
    int lo = hi < 0 ? -1 : hex_digit(p[1]);
    if (lo < 0) return false;
    out[n++] = static_cast<uint8_t>(hi << 4 | lo);
    p += 2;
    if (n < kFingerprintBytes && (*p == ':' || *p == ' ')) ++p;
  }
  return n == kFingerprintBytes && *p == '\0';
}

bool write_atomic(const char* path, const char* data, size_t len) {
  char tmp[40];
  snprintf(tmp, sizeof(tmp), "%s.tmp", path);
  File f = LittleFS.open(tmp, "w");
  if (!f) return false;
  bool ok = f.write(reinterpret_cast<const uint8_t*>(data), len) == len;
  f.close();
  if (!ok) return false;
  return LittleFS.rename(tmp, path);  // replaces `path` in one step
}

size_t read_file(const char* path, char* buf, size_t cap) {
  File f = LittleFS.open(path, "r");
  if (!f) return 0;
  size_t n = f.read(reinterpret_cast<uint8_t*>(buf), cap - 1);
  f.close();
  buf[n] = '\0';
  return n;
}

}  // namespace

bool settings_mount() { return LittleFS.begin(); }

bool settings_set(Settings* s, const char* key, const char* value, const char** why) {
  Field f[kFields];
  size_t n = fields(s, f);
  for (size_t i = 0; i < n; ++i) {
    if (strcmp(f[i].name, key) != 0) continue;
    if (f[i].number) {
      char* end = nullptr;
      long v = strtol(value, &end, 10);
      if (end == value || *end != '\0' || v < 1 || v > 65535) {
        *why = "broker_port must be 1-65535";
        return false;
      }
      *f[i].number = static_cast<unsigned>(v);
      return true;
    }
    if (strlen(value) >= f[i].cap) {
      *why = "value too long";
      return false;
    }
    if (strcmp(key, "rig_id") == 0 && !rigcore::rig_id_valid(value)) {
      *why = "rig_id must be 1-32 chars of [a-z0-9-]";
      return false;
    }
    if (strcmp(key, "broker_fp") == 0 && value[0]) {
      uint8_t fp[kFingerprintBytes];
      if (!parse_fingerprint(value, fp)) {
        *why = "broker_fp must be the SHA-1 fingerprint of the broker's certificate: 20 hex "
               "bytes (AA:BB:... or 40 hex digits), or empty for plain MQTT";
        return false;
      }
      // Stored in one form, AA:BB:..., whichever form it was given in.
      char* out = f[i].text;
      for (size_t b = 0; b < kFingerprintBytes; ++b) {
        snprintf(out + 3 * b, 4, b + 1 < kFingerprintBytes ? "%02X:" : "%02X", fp[b]);
      }
      return true;
    }
    strcpy(f[i].text, value);
    return true;
  }
  *why = kKeys;
  return false;
}

bool settings_fingerprint(const Settings& s, uint8_t out[20]) {
  return s.broker_fp[0] && parse_fingerprint(s.broker_fp, out);
}

bool settings_load(Settings* s) {
  static char buf[kFileMax];
  size_t len = read_file(kSettingsPath, buf, sizeof(buf));
  if (len == 0) return false;
  size_t bad = 0;
  static jsmntok_t toks[2 * kFields + 8];
  if (!rigcore::json_valid(buf, len, &bad)) {
    Serial.printf("# settings: %s is not JSON (byte %u)\n", kSettingsPath, unsigned(bad));
    return false;
  }
  int n = rigcore::json_tokenize(buf, len, toks, sizeof(toks) / sizeof(toks[0]));
  if (n < 1 || toks[0].type != JSMN_OBJECT) {
    Serial.printf("# settings: %s must be one small JSON object\n", kSettingsPath);
    return false;
  }
  int i = 1;
  for (int k = 0; k < toks[0].size && i + 1 < n; ++k) {
    char key[24];
    char value[80];
    const jsmntok_t& v = toks[i + 1];
    if (rigcore::json_str_copy(buf, toks[i], key, sizeof(key)) < 0) key[0] = '\0';
    if (v.type == JSMN_STRING) {
      if (rigcore::json_str_copy(buf, v, value, sizeof(value)) < 0) value[0] = '\0';
    } else {
      size_t vl = static_cast<size_t>(v.end - v.start);
      if (vl >= sizeof(value)) vl = sizeof(value) - 1;
      memcpy(value, buf + v.start, vl);
      value[vl] = '\0';
    }
    const char* why = nullptr;
    if (!settings_set(s, key, value, &why)) Serial.printf("# settings: %s: %s\n", key, why);
    i = rigcore::json_skip(toks, n, i + 1);
  }
  return true;
}

bool settings_save(const Settings& in) {
  Settings copy = in;
  Field f[kFields];
  size_t n = fields(&copy, f);
  static char buf[kFileMax];
  rigcore::Text t(buf, sizeof(buf));
  t.c('{');
  for (size_t i = 0; i < n; ++i) {
    if (i) t.c(',');
    t.json_str(f[i].name).c(':');
    if (f[i].number) {
      t.u32(*f[i].number);
    } else {
      t.json_str(f[i].text);
    }
  }
  t.c('}');
  return !t.overflow() && write_atomic(kSettingsPath, t.c_str(), t.size());
}

void settings_print(const Settings& in) {
  Settings copy = in;
  Field f[kFields];
  size_t n = fields(&copy, f);
  for (size_t i = 0; i < n; ++i) {
    char value[80];
    const char* why = nullptr;
    settings_get(in, f[i].name, value, sizeof(value), &why);
    Serial.printf("%-12s %s\n", f[i].name, value);
  }
}

bool settings_get(const Settings& in, const char* key, char* out, size_t cap, const char** why) {
  Settings copy = in;
  Field f[kFields];
  size_t n = fields(&copy, f);
  for (size_t i = 0; i < n; ++i) {
    if (strcmp(f[i].name, key) != 0) continue;
    if (f[i].number) {
      snprintf(out, cap, "%u", *f[i].number);
    } else if (f[i].secret) {
      snprintf(out, cap, "%s", f[i].text[0] ? "(set)" : "(empty)");
    } else {
      snprintf(out, cap, "%s", f[i].text);
    }
    return true;
  }
  *why = kKeys;
  return false;
}

namespace {

// The EEPROM record: magic, length, CRC-32 of the JSON, the JSON (the get_config object).
constexpr uint32_t kCalMagic = 0x41524331;  // "ARC1"
constexpr size_t kCalHeader = 12;
constexpr size_t kCalSize = kCalHeader + rigcore::kMaxPayload;

uint32_t crc32(const uint8_t* p, size_t n) {
  uint32_t c = 0xFFFFFFFFu;
  for (size_t i = 0; i < n; ++i) {
    c ^= p[i];
    for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
  }
  return ~c;
}

uint32_t get32(const uint8_t* p) {
  return static_cast<uint32_t>(p[0]) | static_cast<uint32_t>(p[1]) << 8 |
         static_cast<uint32_t>(p[2]) << 16 | static_cast<uint32_t>(p[3]) << 24;
}
void put32(uint8_t* p, uint32_t v) {
  for (int i = 0; i < 4; ++i) p[i] = static_cast<uint8_t>(v >> (8 * i));
}

// The calibration from the EEPROM sector; 0 when there is no intact record.
size_t calibration_read(char* buf, size_t cap) {
  EEPROM.begin(kCalSize);
  const uint8_t* d = EEPROM.getConstDataPtr();
  size_t len = get32(d + 4);
  size_t n = 0;
  if (get32(d) == kCalMagic && len > 0 && len < cap && len <= rigcore::kMaxPayload &&
      crc32(d + kCalHeader, len) == get32(d + 8)) {
    memcpy(buf, d + kCalHeader, len);
    buf[len] = '\0';
    n = len;
  }
  EEPROM.end();
  return n;
}

bool calibration_write(const char* json, size_t len) {
  if (len > rigcore::kMaxPayload) return false;
  EEPROM.begin(kCalSize);
  uint8_t* d = EEPROM.getDataPtr();
  put32(d, kCalMagic);
  put32(d + 4, static_cast<uint32_t>(len));
  put32(d + 8, crc32(reinterpret_cast<const uint8_t*>(json), len));
  memcpy(d + kCalHeader, json, len);
  bool ok = EEPROM.commit();
  EEPROM.end();
  return ok;
}

}  // namespace

rigcore::Config rig_config_load(rigcore::Codec& codec) {
  rigcore::Config cfg = rigcore::config_defaults();
  static char buf[rigcore::kMaxPayload + 2];
  // The EEPROM copy first (it survives uploadfs); the file if that record is torn or missing.
  const char* from = "EEPROM";
  size_t len = calibration_read(buf, sizeof(buf));
  if (len == 0) {
    from = kRigConfigPath;
    len = read_file(kRigConfigPath, buf, sizeof(buf));
  }
  if (len == 0) return cfg;
  char msg_buf[rigcore::kMsgMax];
  rigcore::Text msg(msg_buf, sizeof(msg_buf));
  rigcore::Err err = codec.read_config_file(buf, len, cfg, &cfg, msg);
  if (err != rigcore::Err::kOk) {
    Serial.printf("# config: %s refused (%s %s); using defaults\n", from,
                  rigcore::err_name(err), msg.c_str());
  }
  return cfg;
}

// The file first, then the EEPROM: a power cut during the sector's erase and write leaves a
// torn record (its CRC fails) and the file still holds the new config.
bool rig_config_save(const char* json, size_t len) {
  bool file_ok = write_atomic(kRigConfigPath, json, len);
  bool eeprom_ok = calibration_write(json, len);
  return file_ok || eeprom_ok;
}
