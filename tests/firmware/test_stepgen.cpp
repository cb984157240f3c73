// Step generator units: ticked as the timer would tick it, the pulse train arrives exactly,
// respects the rate cap and the driver's timing (pulse width, direction set-up), ramps into
// and out of a move, stops with a ramp, halts at once, and reverses on a re-target behind it.
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "motion.h"
#include "stepgen.h"

namespace {

using rigcore::StepGen;

// Ticks `g` and records the tick of every rising edge; checks the pin rules on the way.
struct Driver {
  StepGen g;
  std::vector<uint64_t> rises;
  uint64_t tick = 0;
  bool step_high = false;
  uint64_t last_dir_change = 0;
  bool dir_forward = true;
  int64_t pulses_signed = 0;

  void run(uint64_t ticks) {
    for (uint64_t i = 0; i < ticks; ++i) {
      uint8_t out = g.tick();
      ++tick;
      if (out & rigcore::kStepFall) {
        EXPECT_TRUE(step_high);
        step_high = false;
      }
      if (out & rigcore::kDirChange) {
        EXPECT_FALSE(step_high) << "direction changed while STEP was high, tick " << tick;
        EXPECT_FALSE(out & rigcore::kStepRise) << "direction and step in one tick " << tick;
        dir_forward = g.forward();
        last_dir_change = tick;
      }
      if (out & rigcore::kStepRise) {
        EXPECT_FALSE(step_high);
        EXPECT_GT(tick, last_dir_change) << "no direction set-up time before a step";
        step_high = true;
        rises.push_back(tick);
        pulses_signed += dir_forward ? 1 : -1;
      }
    }
  }
  bool run_until_rest(uint64_t max_ticks) {
    for (uint64_t i = 0; i < max_ticks; ++i) {
      run(1);
      if (!g.moving()) return true;
    }
    return false;
  }
};

constexpr float kSpd = 113.78f;  // steps/deg with the default gearing

TEST(StepGen, AMoveMakesExactlyItsStepsInAboutTheTrapezoidsTime) {
  Driver d;
  float v = 30 * kSpd, a = 60 * kSpd;
  int32_t target = static_cast<int32_t>(std::lround(90 * kSpd));
  d.g.move_to(target, v, a);
  EXPECT_TRUE(d.g.moving());  // before the timer has even taken the request
  ASSERT_TRUE(d.run_until_rest(20 * rigcore::kStepTickHz));
  EXPECT_EQ(d.g.position(), target);
  EXPECT_EQ(d.pulses_signed, target);
  EXPECT_EQ(d.rises.size(), static_cast<size_t>(target));
  double secs = static_cast<double>(d.rises.back()) / rigcore::kStepTickHz;
  EXPECT_NEAR(secs, rigcore::trapezoid_duration(90, 30, 60), 0.02);
}

TEST(StepGen, CruisesAtTheRequestedRateAndNeverFasterThanTheCap) {
  Driver d;
  d.g.move_to(100000, 1e6f, 1e7f);  // asks far beyond the cap
  d.run(2 * rigcore::kStepTickHz);
  uint64_t min_gap = UINT64_MAX;
  for (size_t i = 1; i < d.rises.size(); ++i) min_gap = std::min(min_gap, d.rises[i] - d.rises[i - 1]);
  EXPECT_GE(min_gap, rigcore::kStepTickHz / static_cast<uint64_t>(rigcore::kMaxStepRate) - 1);
  // The second second is all cruise: the cap's rate, give or take one step.
  size_t in_second = 0;
  for (uint64_t t : d.rises) in_second += t > rigcore::kStepTickHz;
  EXPECT_NEAR(static_cast<double>(in_second), rigcore::kMaxStepRate, 1.0);
}

TEST(StepGen, StopRampsDownOverAboutTheBrakingDistance) {
  Driver d;
  float v = 30 * kSpd, a = 60 * kSpd;
  d.g.move_to(1000000, v, a);
  d.run(rigcore::kStepTickHz);  // at cruise after 0.5 s
  int32_t at_stop = d.g.position();
  d.g.stop();
  EXPECT_TRUE(d.g.moving());
  ASSERT_TRUE(d.run_until_rest(5 * rigcore::kStepTickHz));
  double braked = d.g.position() - at_stop;
  EXPECT_NEAR(braked, v * v / (2 * a), 0.02 * v * v / (2 * a));
}

TEST(StepGen, HaltStopsOnTheNextTick) {
  Driver d;
  d.g.move_to(1000000, 30 * kSpd, 60 * kSpd);
  d.run(rigcore::kStepTickHz);
  d.g.halt();
  EXPECT_FALSE(d.g.moving());
  size_t before = d.rises.size();
  d.run(1000);
  EXPECT_EQ(d.rises.size(), before);
  EXPECT_FALSE(d.g.moving());
}

TEST(StepGen, ATargetBehindItBrakesReversesAndArrives) {
  Driver d;
  d.g.move_to(5000, 30 * kSpd, 60 * kSpd);
  d.run(rigcore::kStepTickHz);
  d.g.move_to(-200, 30 * kSpd, 60 * kSpd);
  ASSERT_TRUE(d.run_until_rest(20 * rigcore::kStepTickHz));
  EXPECT_EQ(d.g.position(), -200);
  EXPECT_EQ(d.pulses_signed, -200);
}

TEST(StepGen, SetPositionIsSeenAtOnceAndMakesNoStep) {
  Driver d;
  d.g.set_position(-11150);
  EXPECT_EQ(d.g.position(), -11150);
  EXPECT_FALSE(d.g.moving());
  d.run(100);
  EXPECT_EQ(d.g.position(), -11150);
  EXPECT_TRUE(d.rises.empty());
  d.g.move_to(-11100, 20 * kSpd, 60 * kSpd);
  ASSERT_TRUE(d.run_until_rest(5 * rigcore::kStepTickHz));
  EXPECT_EQ(d.g.position(), -11100);
  EXPECT_EQ(d.rises.size(), 50u);
}

TEST(StepGen, AOneStepMoveFinishes) {
  Driver d;
  d.g.move_to(1, 20 * kSpd, 60 * kSpd);
  ASSERT_TRUE(d.run_until_rest(rigcore::kStepTickHz));
  EXPECT_EQ(d.g.position(), 1);
  EXPECT_EQ(d.rises.size(), 1u);
}

}  // namespace
