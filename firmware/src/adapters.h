// rigcore's hardware interfaces on the board: the step generator for the arc (ticked by the
// timer interrupt), Servo for the turntable, digital inputs. Thin translations only
// (degrees <-> steps, pins); no decisions.
#pragma once

#include <Arduino.h>
#include <Servo.h>

#include "board.h"
#include "config.h"
#include "hal.h"
#include "stepgen.h"

class StepperAxis : public rigcore::Axis {
 public:
  explicit StepperAxis(rigcore::StepGen& gen) : gen_(gen) {}
  void begin() {
    pinMode(board::kPinStep, OUTPUT);
    pinMode(board::kPinDir, OUTPUT);
    digitalWrite(board::kPinStep, LOW);
    digitalWrite(board::kPinDir, HIGH);  // the generator starts out forward
    pinMode(board::kPinEnable, OUTPUT);
    digitalWrite(board::kPinEnable, LOW);  // enabled; the e-stop's contact can still cut it
  }
  void apply_config(const rigcore::Config& c) override {
    float keep = position();
    steps_per_deg_ = rigcore::steps_per_deg(c);
    gen_.set_position(to_steps(keep));
  }
  void set_speed(float max_dps, float accel_dps2) override {
    speed_ = max_dps * steps_per_deg_;
    accel_ = accel_dps2 * steps_per_deg_;
  }
  void target(float deg) override { gen_.move_to(to_steps(deg), speed_, accel_); }
  float position() const override { return static_cast<float>(gen_.position()) / steps_per_deg_; }
  void run(uint32_t) override {}  // the timer interrupt makes the steps
  bool moving() const override { return gen_.moving(); }
  void stop() override { gen_.stop(); }
  void halt() override { gen_.halt(); }
  void set_position(float deg) override { gen_.set_position(to_steps(deg)); }

 private:
  int32_t to_steps(float deg) const { return static_cast<int32_t>(lroundf(deg * steps_per_deg_)); }
  rigcore::StepGen& gen_;
  float steps_per_deg_ = 1;
  float speed_ = 1;
  float accel_ = 1;
};

class ServoPin : public rigcore::ServoOut {
 public:
  // attach() with an explicit pulse range (the library's default is not ours) and the first
  // pulse rigcore will send, so the servo does not snap to the library's 1500 us at boot.
  void begin(uint16_t min_us, uint16_t max_us, uint16_t first_us) {
    servo_.attach(board::kPinServo, min_us, max_us, first_us);
  }
  void write_us(uint16_t us) override { servo_.writeMicroseconds(us); }

 private:
  Servo servo_;
};

class BoardInputs : public rigcore::Inputs {
 public:
  void begin() {
    pinMode(board::kPinEndstop, INPUT_PULLUP);
    pinMode(board::kPinEstop, INPUT_PULLUP);
    if (board::kPinStall >= 0) pinMode(board::kPinStall, INPUT);
  }
  bool endstop() override { return digitalRead(board::kPinEndstop) == board::kEndstopPressedLevel; }
  bool arc_stalled() override {
    return board::kPinStall >= 0 && digitalRead(board::kPinStall) == HIGH;
  }
  bool estop_switch() override { return digitalRead(board::kPinEstop) == board::kEstopPressedLevel; }
};
