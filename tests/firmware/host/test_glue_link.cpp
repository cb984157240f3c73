// The glue's link life cycle against a real broker: a dropped connection gives the will
// (offline) and a reconnect restores online and the state; a stall longer than keepalive is
// noticed by the firmware, which closes, and reconnects once the radio is back; Wi-Fi is begun
// once per association, never again while it is under way.
#include <gtest/gtest.h>

#include "board.h"
#include "glue_harness.h"
#include "hostsim.h"

namespace {

using gluetest::Board;
using gluetest::Broker;
using gluetest::Subscriber;

TEST(GlueLink, ADroppedConnectionGivesTheWillAndReconnectRestoresOnlineAndState) {
  Broker broker;
  Subscriber sub(broker.port(), "arcscan/v1/g1/#");
  Board b(broker.port());
  b.boot();
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "online") && sub.has("/state"); }, 5000));
  EXPECT_EQ(sub.count("/event", "\"boot\""), 1u);
  sub.clear();
  hostsim::net_drop();
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "offline"); }, 3000)) << [&] {
    std::string all;
    for (auto& m : sub.messages()) all += m.topic + " " + m.payload + "\n";
    return all;
  }();
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "online"); }, 10000));
  EXPECT_TRUE(b.run_until([&] { return sub.has("/state", "\"mode\":\"unhomed\""); }, 2000)) << [&] {
    std::string all;
    for (auto& m : sub.messages()) all += m.topic + " " + m.payload + "\n";
    return all;
  }();
  EXPECT_EQ(sub.count("/event", "\"boot\""), 0u);  // boot only once per power-up
  EXPECT_EQ(hostsim::net_connects(), 2u);
}

TEST(GlueLink, AStallLongerThanKeepaliveIsDetectedAndTheRigComesBack) {
  Broker broker;
  Subscriber sub(broker.port(), "arcscan/v1/g1/#");
  Board b(broker.port());
  b.boot();
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "online"); }, 5000));
  sub.clear();
  hostsim::net_set_stalled(true);
  // Two keepalive periods without an answer: PubSubClient gives up and closes the socket,
  // which the broker sees as the rig vanishing.
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "offline"); }, 25000));
  hostsim::net_set_stalled(false);
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "online"); }, 40000));
  EXPECT_TRUE(b.run_until([&] { return sub.has("/state"); }, 2000));
  // Only idle reconnects waited: a TCP connect into the stall (kTcpTimeoutMs), a CONNACK.
  EXPECT_LE(b.worst_wait_us, (board::kTcpTimeoutMs + board::kMqttSocketTimeoutS * 1000u) * 1000u);
}

TEST(GlueLink, WifiIsBegunOnceWhileItAssociates) {
  Broker broker;
  Board b(broker.port(), 6000);  // association slower than the first backoff (1 s)
  b.boot();
  b.run(5000);
  EXPECT_EQ(hostsim::wifi_begins(), 1u);
  EXPECT_TRUE(b.run_until([] { return hostsim::net_connects() > 0; }, 5000));
  EXPECT_EQ(hostsim::wifi_begins(), 1u);
}

}  // namespace
