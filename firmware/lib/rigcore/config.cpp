// Config key table, defaults, validation rules and derived quantities (spec: "Config").
// Validation never changes a config: a refused set_config leaves the old one in force.
#include "config.h"

#include <math.h>
#include <string.h>

namespace rigcore {

// name, integer, min_exclusive, min, max, default
const ConfigKeyInfo kConfigKeys[kConfigKeyCount] = {
    {"motor_steps", true, false, 1, 1000, 200},
    {"microsteps", true, false, 1, 256, 16},
    {"pinion_teeth", true, false, 4, 200, 10},
    {"arc_teeth", true, false, 10, 2000, 128},
    {"arc_min", false, false, -180, 180, -95},
    {"arc_max", false, false, -180, 180, 95},
    {"table_min", false, false, 0, 180, 0},
    {"table_max", false, false, 0, 180, 180},
    {"arc_max_speed", false, true, 0, 40, 30},
    {"arc_accel", false, true, 0, 500, 60},
    {"arc_home_speed", false, true, 0, 40, 20},
    {"arc_home", false, false, -180, 180, -98},
    {"home_backoff", false, true, 0, 20, 3},
    {"home_timeout", false, true, 0, 600, 30},
    {"table_max_speed", false, true, 0, 360, 60},
    {"settle_time", false, false, 0, 10, 0.3f},
    {"servo_min_us", true, false, 400, 2600, 500},
    {"servo_max_us", true, false, 400, 2600, 2400},
    {"table_trim", false, false, -10, 10, 0},
    {"state_hz", false, true, 0, 20, 5},
    {"heartbeat", false, false, 0.5f, 60, 5},
};

Config config_defaults() {
  Config c;
  for (int k = 0; k < kConfigKeyCount; ++k) c.v[k] = kConfigKeys[k].def;
  return c;
}

int config_key_index(const char* name) {
  for (int k = 0; k < kConfigKeyCount; ++k) {
    if (strcmp(kConfigKeys[k].name, name) == 0) return k;
  }
  return -1;
}

float steps_per_deg(const Config& c) {
  return c[kMotorSteps] * c[kMicrosteps] * c[kArcTeeth] / c[kPinionTeeth] / 360.0f;
}

namespace {

bool is_power_of_two(float v) {
  uint32_t n = static_cast<uint32_t>(v);
  return n != 0 && (n & (n - 1)) == 0;
}

int below(ConfigKey a, ConfigKey b, const Config& c, Text& msg) {
  if (c[a] < c[b]) return -1;
  msg.s(kConfigKeys[a].name).c(' ').num(c[a]).s(" must be below ").s(kConfigKeys[b].name)
      .c(' ').num(c[b]);
  return a;
}

}  // namespace

int config_validate(const Config& c, Text& msg) {
  for (int k = 0; k < kConfigKeyCount; ++k) {
    const ConfigKeyInfo& info = kConfigKeys[k];
    float v = c.v[k];
    bool low = info.min_exclusive ? !(v > info.min) : !(v >= info.min);
    if (!isfinite(v) || low || v > info.max) {
      msg.s(info.name).c(' ').num(v, kMaxDecimals).s(" outside ").c(info.min_exclusive ? '(' : '[')
          .num(info.min).s(", ").num(info.max).c(']');
      return k;
    }
    if (info.integer && v != floorf(v)) {
      msg.s(info.name).s(" must be an integer");
      return k;
    }
  }
  if (!is_power_of_two(c[kMicrosteps])) {
    msg.s("microsteps ").num(c[kMicrosteps]).s(" must be a power of two");
    return kMicrosteps;
  }
  int bad;
  if ((bad = below(kArcMin, kArcMax, c, msg)) >= 0) return bad;
  if ((bad = below(kTableMin, kTableMax, c, msg)) >= 0) return bad;
  if ((bad = below(kServoMinUs, kServoMaxUs, c, msg)) >= 0) return bad;
  if ((bad = below(kArcHome, kArcMin, c, msg)) >= 0) return bad;
  if (c[kArcHomeSpeed] > c[kArcMaxSpeed]) {
    msg.s("arc_home_speed ").num(c[kArcHomeSpeed]).s(" above arc_max_speed ")
        .num(c[kArcMaxSpeed]);
    return kArcHomeSpeed;
  }
  float spd = steps_per_deg(c);
  if (spd < kMinStepsPerDeg || spd > kMaxStepsPerDeg) {
    msg.s("microsteps: ").num(spd).s(" steps/deg outside [").num(kMinStepsPerDeg).s(", ")
        .num(kMaxStepsPerDeg).c(']');
    return kMicrosteps;
  }
  float rate = c[kArcMaxSpeed] * spd;
  if (rate > kMaxStepRate) {
    msg.s("arc_max_speed ").num(c[kArcMaxSpeed]).s(" needs ").num(floorf(rate))
        .s(" steps/s, over ").num(kMaxStepRate);
    return kArcMaxSpeed;
  }
  return -1;
}

void config_merge(const Config& base, const ConfigPatch& patch, Config* out) {
  *out = base;
  for (int k = 0; k < kConfigKeyCount; ++k) {
    if (patch.present & (1u << k)) out->v[k] = static_cast<float>(patch.v[k]);
  }
}

bool config_changes_geometry(const Config& before, const Config& after) {
  static const ConfigKey kGeometry[] = {kMotorSteps, kMicrosteps, kPinionTeeth, kArcTeeth,
                                        kArcHome};
  for (ConfigKey k : kGeometry) {
    if (before[k] != after[k]) return true;
  }
  return false;
}

uint16_t servo_pulse_us(const Config& c, float table_deg) {
  float lo = c[kServoMinUs];
  float hi = c[kServoMaxUs];
  float us = lo + (table_deg + c[kTableTrim]) / 180.0f * (hi - lo);
  if (us < lo) us = lo;
  if (us > hi) us = hi;
  return static_cast<uint16_t>(us + 0.5f);
}

}  // namespace rigcore
