// The rig's edges as small interfaces: axes, inputs and the message sink. The device fills them
// with AccelStepper/Servo/PubSubClient, rig-sim with models; rigcore never sees which.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "config.h"

namespace rigcore {

// One motion axis in degrees. Every call returns at once; run() advances motion up to now_ms.
class Axis {
 public:
  virtual void apply_config(const Config& c) = 0;            // scale, pulse range, ...
  virtual void set_speed(float max_dps, float accel_dps2) = 0;
  virtual void target(float deg) = 0;
  virtual float position() const = 0;
  virtual void run(uint32_t now_ms) = 0;
  virtual bool moving() const = 0;
  virtual void stop() = 0;                 // decelerate to rest
  virtual void halt() = 0;                 // stop at once, no deceleration
  virtual void set_position(float deg) = 0;  // redefine where the axis is (homing)

 protected:
  ~Axis() = default;  // never deleted through the interface: no heap, no deleting destructor
};

// Digital inputs the core reads every loop.
class Inputs {
 public:
  virtual bool endstop() = 0;      // arc endstop closed
  virtual bool arc_stalled() = 0;  // arc driver's stall/diag line; false when not wired
  // The hardware e-stop switch is pressed (or its wire is broken); false when none is wired.
  virtual bool estop_switch() { return false; }

 protected:
  ~Inputs() = default;
};

// The three rig -> host topics whose payloads rigcore writes.
enum class Topic : uint8_t { kAck, kEvent, kState };

class Sink {
 public:
  // One complete JSON payload; the transport adds the topic, QoS and retain (state only).
  virtual void publish(Topic topic, const char* payload, size_t len) = 0;

 protected:
  ~Sink() = default;
};

// The servo's pulse output (Servo::writeMicroseconds on the device).
class ServoOut {
 public:
  virtual void write_us(uint16_t us) = 0;

 protected:
  ~ServoOut() = default;
};

}  // namespace rigcore
