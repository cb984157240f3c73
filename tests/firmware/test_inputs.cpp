// Inputs the rig must trust: the endstop faults any move that reaches it (a single-sample
// glitch does not), the hardware e-stop switch latches the e-stop and holds off reset, and
// the console's jog moves an unhomed arc only a little and leaves it unhomed.
#include <gtest/gtest.h>

#include "harness.h"

namespace {

using rigcore::Mode;

class SwitchInputs : public rigcore::Inputs {
 public:
  bool endstop() override { return endstop_closed; }
  bool arc_stalled() override { return false; }
  bool estop_switch() override { return estop_pressed; }
  bool endstop_closed = false;
  bool estop_pressed = false;
};

class NullServo : public rigcore::ServoOut {
 public:
  void write_us(uint16_t) override {}
};

struct Board {
  fwtest::RecordingSink sink;
  sim::SimArc arc;
  NullServo out;
  rigcore::ServoAxis table{out};
  SwitchInputs in;
  rigcore::Rig rig{arc, table, in, sink};
  rigcore::Dispatcher d{rig, sink};
  uint32_t t = 0;
  Board() { rig.begin(rigcore::config_defaults(), 0); }
  void send(const std::string& p) { d.handle(p.data(), p.size(), t); }
  void tick(uint32_t ms) {
    for (uint32_t i = 0; i < ms; ++i) rig.loop(++t);
  }
  // Homes against a switch that closes when the counter is below -98 (counter = mechanism).
  void home() {
    send(R"({"id":"h","op":"home"})");
    for (int i = 0; i < 60000 && rig.mode() == Mode::kHoming; ++i) {
      in.endstop_closed = arc.physical() <= -98.0f;
      tick(1);
    }
    in.endstop_closed = false;
  }
  std::string last_event_code() const {
    const auto* ev = sink.last(rigcore::Topic::kEvent);
    return ev && ev->json.has("code") ? ev->json.at("code").str : "";
  }
};

TEST(Inputs, TheEndstopClosingDuringAMoveLatchesAFault) {
  Board b;
  b.home();
  ASSERT_EQ(b.rig.mode(), Mode::kIdle);
  b.send(R"({"id":"m1","op":"move","arc":40})");
  b.tick(200);
  b.in.endstop_closed = true;
  b.tick(rigcore::kDebounceMs + 1);
  EXPECT_EQ(b.rig.mode(), Mode::kFault);
  EXPECT_EQ(b.last_event_code(), "F_ENDSTOP_HIT");
  EXPECT_FALSE(b.arc.moving());
  EXPECT_FALSE(b.rig.homed());
}

TEST(Inputs, AOneMillisecondGlitchOnTheEndstopIsIgnored) {
  Board b;
  b.home();
  b.send(R"({"id":"m1","op":"move","arc":40})");
  b.tick(200);
  b.in.endstop_closed = true;
  b.tick(1);
  b.in.endstop_closed = false;
  b.tick(50);
  EXPECT_EQ(b.rig.mode(), Mode::kMoving);
}

TEST(Inputs, TheEstopSwitchLatchesTheEstopAndHoldsOffReset) {
  Board b;
  b.home();
  b.send(R"({"id":"m1","op":"move","arc":40})");
  b.tick(200);
  b.in.estop_pressed = true;
  b.tick(rigcore::kDebounceMs + 1);
  EXPECT_EQ(b.rig.mode(), Mode::kEstop);
  EXPECT_FALSE(b.arc.moving());
  b.send(R"({"id":"r1","op":"reset"})");
  EXPECT_EQ(b.sink.last(rigcore::Topic::kAck)->json.at("err").str, "E_ESTOP");
  b.in.estop_pressed = false;
  b.tick(rigcore::kDebounceMs + 1);
  b.send(R"({"id":"r2","op":"reset"})");
  EXPECT_TRUE(b.sink.last(rigcore::Topic::kAck)->json.at("ok").b);
  EXPECT_EQ(b.rig.mode(), Mode::kUnhomed);
}

TEST(Inputs, AnUnhomedJogMovesALittleAndStaysUnhomed) {
  Board b;
  char buf[rigcore::kMsgMax];
  rigcore::Text msg(buf, sizeof(buf));
  EXPECT_EQ(b.rig.jog(true, 25, b.t, msg), rigcore::Err::kRange);
  msg.clear();
  ASSERT_EQ(b.rig.jog(true, 5, b.t, msg), rigcore::Err::kOk);
  b.tick(3000);
  EXPECT_EQ(b.rig.mode(), Mode::kUnhomed);
  EXPECT_NEAR(b.arc.position(), 5.0f, 1e-3);
}

TEST(Inputs, AHomedJogKeepsToTheLimits) {
  Board b;
  b.home();
  char buf[rigcore::kMsgMax];
  rigcore::Text msg(buf, sizeof(buf));
  EXPECT_EQ(b.rig.jog(true, -5, b.t, msg), rigcore::Err::kRange);  // -95 - 5 is below arc_min
  EXPECT_STREQ(msg.c_str(), "arc -100 outside [-95, 95]");
  msg.clear();
  ASSERT_EQ(b.rig.jog(true, 10, b.t, msg), rigcore::Err::kOk);
  b.tick(3000);
  EXPECT_EQ(b.rig.mode(), Mode::kIdle);
  EXPECT_NEAR(b.arc.position(), -85.0f, 1e-3);
}

}  // namespace
