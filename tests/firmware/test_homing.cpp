// Homing units: seek to the endstop, zero at arc_home, back off; faults for a timeout and for
// an endstop that stays closed; an endstop closed at the start; stop during homing.
#include <gtest/gtest.h>

#include "harness.h"
#include "motion.h"

namespace {

using fwtest::Bench;
using rigcore::Mode;

TEST(Homing, SeeksTheEndstopZeroesAtArcHomeAndBacksOff) {
  Bench b;
  b.send(R"({"id":"h1","op":"home"})");
  EXPECT_EQ(b.rig.rig().mode(), Mode::kHoming);
  float min_phys = 0;
  ASSERT_TRUE(b.until([&] {
    min_phys = std::min(min_phys, b.rig.arc().physical());
    return b.rig.rig().mode() == Mode::kIdle;
  }));
  EXPECT_TRUE(b.rig.rig().homed());
  EXPECT_FLOAT_EQ(b.rig.arc().position(), -95.0f);  // arc_home -98 + back-off 3
  EXPECT_NEAR(b.rig.arc().physical(), -95.0f, 0.05f);  // the counter now matches the mechanism
  EXPECT_LE(min_phys, sim::kEndstopDeg);
  auto homed = b.events("homed");
  ASSERT_EQ(homed.size(), 1u);
  EXPECT_EQ(homed[0]->json.at("id").str, "h1");
}

TEST(Homing, TimesOutIntoAFaultWhenTheEndstopNeverCloses) {
  sim::Faults f;
  f.endstop_never = true;
  rigcore::Config c = rigcore::config_defaults();
  c.v[rigcore::kHomeTimeout] = 2;
  Bench b(f, c);
  uint32_t t0 = b.now;
  b.send(R"({"id":"h1","op":"home"})");
  ASSERT_TRUE(b.until_mode(Mode::kFault));
  EXPECT_NEAR(b.now - t0, 2000, 3);
  auto fault = b.events("fault");
  ASSERT_EQ(fault.size(), 1u);
  EXPECT_EQ(fault[0]->json.at("code").str, "F_HOME_TIMEOUT");
  EXPECT_EQ(b.events("stopped").at(0)->json.at("reason").str, "fault");
  EXPECT_FALSE(b.rig.arc().moving());
}

// An endstop input that can be held closed, to model a welded switch.
class StuckInputs : public rigcore::Inputs {
 public:
  bool endstop() override { return true; }
  bool arc_stalled() override { return false; }
};

class NullServo : public rigcore::ServoOut {
 public:
  void write_us(uint16_t) override {}
};

TEST(Homing, EndstopStillClosedAfterBackoffFaults) {
  fwtest::RecordingSink sink;
  sim::SimArc arc;
  NullServo out;
  rigcore::ServoAxis table(out);
  StuckInputs in;
  rigcore::Rig rig(arc, table, in, sink);
  rigcore::Dispatcher d(rig, sink);
  rig.begin(rigcore::config_defaults(), 0);
  std::string p = R"({"id":"h1","op":"home"})";
  d.handle(p.data(), p.size(), 0);
  uint32_t t = 0;
  while (rig.mode() == Mode::kHoming && t < 60000) rig.loop(++t);
  EXPECT_EQ(rig.mode(), Mode::kFault);
  const auto* ev = sink.last(rigcore::Topic::kEvent);
  ASSERT_NE(ev, nullptr);
  EXPECT_EQ(ev->json.at("code").str, "F_ENDSTOP_STUCK");
  // It did back off before judging: closed at the start means "already on the endstop".
  EXPECT_NEAR(arc.position(), -95.0f, 1e-3);
}

TEST(Homing, StopDuringHomingDeceleratesAndLeavesTheRigUnhomed) {
  Bench b;
  b.send(R"({"id":"h1","op":"home"})");
  b.tick(1000);  // cruising toward the endstop at arc_home_speed
  float at_stop = b.rig.arc().position();
  b.send(R"({"id":"s1","op":"stop"})");
  EXPECT_EQ(b.rig.rig().mode(), Mode::kHoming);  // still ramping down
  ASSERT_TRUE(b.until_mode(Mode::kUnhomed, 5000));
  EXPECT_FALSE(b.rig.arc().moving());
  // It braked at arc_accel from 20 deg/s: v^2 / 2a = 400 / 120 degrees further on.
  EXPECT_NEAR(at_stop - b.rig.arc().position(), 400.0f / 120.0f, 0.05f);
  EXPECT_EQ(b.events("stopped").at(0)->json.at("id").str, "h1");
  EXPECT_EQ(b.events("stopped").at(0)->json.at("reason").str, "stop");
}

TEST(Homing, ApproachesTwiceTheSecondTimeSlowly) {
  Bench b;
  b.send(R"({"id":"h1","op":"home"})");
  int contacts = 0;
  bool closed = false;
  float last = b.rig.arc().physical(), speed_at_contact[2] = {0, 0};
  ASSERT_TRUE(b.until([&] {
    float now = b.rig.arc().physical();
    bool c = now <= sim::kEndstopDeg;
    if (c && !closed && contacts < 2) speed_at_contact[contacts++] = (last - now) * 1000.0f;
    closed = c;
    last = now;
    return b.rig.rig().mode() == Mode::kIdle;
  }));
  ASSERT_EQ(contacts, 2);
  EXPECT_NEAR(speed_at_contact[0], 20.0f, 0.5f);        // arc_home_speed
  EXPECT_NEAR(speed_at_contact[1], 20.0f / 4, 0.5f);    // a quarter of it
  EXPECT_NEAR(b.rig.arc().physical(), -95.0f, 0.02f);  // zeroed by the slow contact
}

TEST(Homing, SeeksNoFurtherThanTheArcsTravelPlusAMargin) {
  sim::Faults f;
  f.endstop_never = true;
  Bench b(f);  // home_timeout 30 s: the travel runs out first
  uint32_t t0 = b.now;
  b.send(R"({"id":"h1","op":"home"})");
  ASSERT_TRUE(b.until_mode(Mode::kFault));
  EXPECT_EQ(b.events("fault").at(0)->json.at("code").str, "F_HOME_TIMEOUT");
  float travel = 95 - (-98) + rigcore::kHomeSeekMargin;
  EXPECT_NEAR(b.rig.arc().physical(), -travel, 0.01f);
  EXPECT_LT(b.now - t0, 12000u);  // 203 deg at 20 deg/s and the ramps, not 30 s
}

TEST(Homing, RehomingFromIdleFindsTheSameZero) {
  Bench b;
  b.home();
  b.send(R"({"id":"m1","op":"move","arc":40})");
  b.until_mode(Mode::kIdle);
  b.send(R"({"id":"h2","op":"home"})");
  ASSERT_TRUE(b.until_mode(Mode::kIdle));
  EXPECT_FLOAT_EQ(b.rig.arc().position(), -95.0f);
  EXPECT_NEAR(b.rig.arc().physical(), -95.0f, 0.05f);
}

TEST(Homing, TableGoesToItsMinimumWhileTheArcHomes) {
  Bench b;
  b.home();
  b.send(R"({"id":"m1","op":"move","table":120})");
  b.until_mode(Mode::kIdle);
  b.send(R"({"id":"h2","op":"home"})");
  b.until_mode(Mode::kIdle);
  EXPECT_FLOAT_EQ(b.rig.table().position(), 0.0f);
  EXPECT_EQ(b.rig.servo().us(), 500);
}

}  // namespace
