// The rig's configuration: one table of keys with types, bounds and defaults, the rules that
// tie keys together, and the quantities derived from them. Never touches hardware or storage.
#pragma once

#include <stdint.h>

#include "stepgen.h"  // kMaxStepRate: what the step generator sustains
#include "text.h"

namespace rigcore {

enum ConfigKey : uint8_t {
  kMotorSteps,
  kMicrosteps,
  kPinionTeeth,
  kArcTeeth,
  kArcMin,
  kArcMax,
  kTableMin,
  kTableMax,
  kArcMaxSpeed,
  kArcAccel,
  kArcHomeSpeed,
  kArcHome,
  kHomeBackoff,
  kHomeTimeout,
  kTableMaxSpeed,
  kSettleTime,
  kServoMinUs,
  kServoMaxUs,
  kTableTrim,
  kStateHz,
  kHeartbeat,
  kConfigKeyCount
};

struct ConfigKeyInfo {
  const char* name;
  bool integer;        // JSON number without a fraction
  bool min_exclusive;  // bound is (min, max] rather than [min, max]
  float min;
  float max;
  float def;
};

extern const ConfigKeyInfo kConfigKeys[kConfigKeyCount];

constexpr float kMinStepsPerDeg = 1.0f;
constexpr float kMaxStepsPerDeg = 2000.0f;

struct Config {
  float v[kConfigKeyCount];
  float operator[](ConfigKey k) const { return v[k]; }
};

// A partial update: the keys present and their values.
struct ConfigPatch {
  uint32_t present;  // bit k set when key k is given
  double v[kConfigKeyCount];
};
static_assert(kConfigKeyCount <= 32, "ConfigPatch::present holds one bit per key");

Config config_defaults();
// Index of the key named `name`, or -1.
int config_key_index(const char* name);
// Checks bounds of every key (table order), then the rules between keys. Returns -1 when the
// config is valid, else the index of the key named in `msg`.
int config_validate(const Config& c, Text& msg);
// Applies `patch` on top of `base` into `out` (no validation).
void config_merge(const Config& base, const ConfigPatch& patch, Config* out);
// True when a patch changes a key that moves the angle <-> step mapping or the home position.
bool config_changes_geometry(const Config& before, const Config& after);

float steps_per_deg(const Config& c);
// Servo pulse for a table angle, calibrated and clamped to the pulse range.
uint16_t servo_pulse_us(const Config& c, float table_deg);

}  // namespace rigcore
