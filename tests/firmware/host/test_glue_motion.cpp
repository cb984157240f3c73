// The glue under a stalled radio: loop() never waits while the socket is stalled, a move's
// step train is the same tick for tick with or without a 1 s stall, and the state catches up
// once the link flows again. Also the control: the stand-in's stall does block a raw write.
#include <gtest/gtest.h>

#include <ESP8266WiFi.h>

#include "board.h"
#include "glue_harness.h"
#include "hostsim.h"

namespace {

using gluetest::Board;
using gluetest::Broker;
using gluetest::Subscriber;

// Worst simulated wait inside one loop() call tolerated while the socket stalls. The glue
// never waits at all while moving (measured 0); a millisecond allows for nothing but slack.
constexpr uint64_t kLoopWaitBoundUs = 1000;

bool mode_is(Subscriber& s, const std::string& mode) {
  return s.last("/state").find("\"mode\":\"" + mode + "\"") != std::string::npos;
}

void boot_and_home(Board& b, Subscriber& s) {
  b.boot();
  ASSERT_TRUE(b.run_until([&] { return s.has("/status", "online") && s.has("/state"); }, 5000));
  s.publish("arcscan/v1/g1/cmd", R"({"id":"h1","op":"home"})");
  ASSERT_TRUE(b.run_until([&] { return s.has("/event", "\"homed\""); }, 20000));
}

// Rising edges of the step pin from `from`, as offsets from the first of them.
std::vector<uint64_t> rises_from(size_t from) {
  std::vector<uint64_t> out;
  const auto& e = hostsim::edges();
  for (size_t i = from; i < e.size(); ++i) {
    if (e[i].pin == board::kPinStep && e[i].level == HIGH) out.push_back(e[i].t_us);
  }
  for (size_t i = out.size(); i-- > 0;) out[i] -= out[0];
  return out;
}

TEST(GlueStall, LoopNeverWaitsWhileTheSocketStallsDuringAMove) {
  Broker broker;
  Subscriber sub(broker.port(), "arcscan/v1/g1/#");
  Board b(broker.port());
  boot_and_home(b, sub);
  float start = hostsim::mech_arc_deg();
  sub.publish("arcscan/v1/g1/cmd", R"({"id":"m1","op":"move","arc":60})");
  ASSERT_TRUE(b.run_until([&] { return mode_is(sub, "moving"); }, 2000));
  hostsim::net_set_stalled(true);
  b.worst_wait_us = b.worst_loop_wall_us = 0;
  b.run(5000);  // 5 s: the send buffer fills within a second of 5 Hz states
  EXPECT_LE(b.worst_wait_us, kLoopWaitBoundUs);
  EXPECT_EQ(b.worst_wait_us, 0u);
  printf("5 s stall while moving: worst loop() wait %llu us (simulated), slowest loop() on this "
         "host %llu us\n",
         static_cast<unsigned long long>(b.worst_wait_us),
         static_cast<unsigned long long>(b.worst_loop_wall_us));
  hostsim::net_set_stalled(false);
  // The link was never dropped (5 s < keepalive) and the latest state goes out at once.
  ASSERT_TRUE(b.run_until([&] { return sub.has("/event", "\"arrived\""); }, 5000));
  EXPECT_TRUE(b.run_until([&] { return mode_is(sub, "idle"); }, 2000));
  EXPECT_NE(sub.last("/state").find("\"arc\":60"), std::string::npos) << sub.last("/state");
  // Every step reached the mechanism: it moved the commanded 155 deg, to the step.
  EXPECT_NEAR(hostsim::mech_arc_deg() - start, 155.0f, 0.5f / 113.78f);
  EXPECT_EQ(hostsim::net_connects(), 1u);
}

TEST(GlueStall, AMovesStepTrainIsUnaffectedByAOneSecondStall) {
  Broker broker;
  Subscriber sub(broker.port(), "arcscan/v1/g1/#");
  Board b(broker.port());
  hostsim::record_pin(board::kPinStep);
  hostsim::record_pin(board::kPinDir);
  boot_and_home(b, sub);

  auto move_and_record = [&](const char* id, bool stall) {
    sub.clear();
    size_t from = hostsim::edges().size();
    sub.publish("arcscan/v1/g1/cmd", std::string(R"({"id":")") + id + R"(","op":"move","arc":0})");
    EXPECT_TRUE(b.run_until([&] { return hostsim::edges().size() > from; }, 2000));
    if (stall) {
      b.run(500);
      hostsim::net_set_stalled(true);
      b.run(1000);
      hostsim::net_set_stalled(false);
    }
    EXPECT_TRUE(b.run_until([&] { return sub.has("/event", "\"arrived\""); }, 20000));
    return rises_from(from);
  };
  std::vector<uint64_t> calm = move_and_record("m1", false);
  sub.publish("arcscan/v1/g1/cmd", R"({"id":"back","op":"move","arc":-95})");
  ASSERT_TRUE(b.run_until([&] { return sub.has("/event", "\"back\""); }, 20000));
  std::vector<uint64_t> stalled = move_and_record("m2", true);
  ASSERT_EQ(calm.size(), 10809u);  // -95 deg to 0 at 113.78 steps/deg
  ASSERT_EQ(stalled.size(), calm.size());
  EXPECT_EQ(stalled, calm);  // every step at the same microsecond of the move
}

TEST(GlueStall, AStalledSocketBlocksARawWriteForItsTimeout) {
  // The control for the tests above: the stand-in's stall is real enough to block what the
  // firmware no longer does (PubSubClient writing into a full socket).
  Broker broker;
  Board b(broker.port(), 0);
  WiFi.begin("lab", "x");
  ASSERT_EQ(WiFi.status(), WL_CONNECTED);
  WiFiClient c;
  c.setTimeout(1000);  // the core's default
  ASSERT_EQ(c.connect("broker.lan", 1883), 1);
  hostsim::net_set_stalled(true);
  uint8_t junk[1500] = {};
  hostsim::reset_waited();
  size_t n = c.write(junk, sizeof(junk));
  EXPECT_EQ(n, WiFiClient::kSendBuffer);
  EXPECT_GE(hostsim::waited_us(), 1000000u);
}

}  // namespace
