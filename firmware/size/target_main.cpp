// The smallest program that pulls in all of rigcore for the ESP8266 size check: static
// objects, one command through the dispatcher, the loop. Never flashed; only measured.
#include "dispatch.h"
#include "motion.h"
#include "rig.h"
#include "stepgen.h"

namespace {

// Stand-ins for the board: an open-loop axis that arrives at once, no inputs, no output.
class NullAxis : public rigcore::Axis {
 public:
  void apply_config(const rigcore::Config&) override {}
  void set_speed(float, float) override {}
  void target(float deg) override { pos_ = deg; }
  float position() const override { return pos_; }
  void run(uint32_t) override {}
  bool moving() const override { return false; }
  void stop() override {}
  void halt() override {}
  void set_position(float deg) override { pos_ = deg; }

 private:
  float pos_ = 0;
};

class NullInputs : public rigcore::Inputs {
 public:
  bool endstop() override { return true; }
  bool arc_stalled() override { return false; }
};

class NullSink : public rigcore::Sink {
 public:
  void publish(rigcore::Topic, const char* payload, size_t len) override {
    sum_ += static_cast<unsigned char>(payload[len / 2]);
  }
  volatile uint32_t sum_ = 0;
};

class NullServo : public rigcore::ServoOut {
 public:
  void write_us(uint16_t us) override { last_ = us; }
  volatile uint16_t last_ = 0;
};

NullAxis g_arc;
NullServo g_servo_out;
rigcore::ServoAxis g_table(g_servo_out);
NullInputs g_inputs;
NullSink g_sink;
rigcore::Rig g_rig(g_arc, g_table, g_inputs, g_sink);
rigcore::Dispatcher g_dispatch(g_rig, g_sink);
rigcore::StepGen g_steps;  // the device's timer interrupt ticks it; here the loop does
volatile uint8_t g_pins = 0;

}  // namespace

// The C runtime the Arduino core provides on the device.
extern "C" void __cxa_pure_virtual() {
  for (;;) {
  }
}

int main() {
  static const char kCmd[] = "{\"id\":\"m1\",\"op\":\"move\",\"arc\":10.5}";
  g_rig.begin(rigcore::config_defaults(), 0);
  g_rig.on_connect(0);
  for (uint32_t t = 1;; ++t) {
    if (t % 1000 == 0) g_dispatch.handle(kCmd, sizeof(kCmd) - 1, t);
    if (t % 1000 == 500) g_steps.move_to(static_cast<int32_t>(t), 3413.0f, 6827.0f);
    g_rig.loop(t);
    g_pins = g_steps.tick();
  }
}
