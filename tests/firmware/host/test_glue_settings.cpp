// The broker_fp setting: the forms of a SHA-1 fingerprint it takes (stored as AA:BB:...), what
// it refuses with a reason, that it survives save and load, and that the glue hands it to the
// BearSSL client, speaks TLS 1.2 only and sends MQTT through that client (the host build's
// stand-in is plain TCP underneath: the handshake itself runs only on the device).
#include <gtest/gtest.h>

#include <WiFiClientSecureBearSSL.h>

#include <fstream>
#include <string>

#include "glue_harness.h"
#include "settings.h"

namespace {

using gluetest::Board;
using gluetest::Broker;
using gluetest::Subscriber;

constexpr const char* kFp = "AB:CD:EF:01:23:45:67:89:AB:CD:EF:01:23:45:67:89:AB:CD:EF:01";
constexpr uint8_t kFpBytes[20] = {0xAB, 0xCD, 0xEF, 0x01, 0x23, 0x45, 0x67, 0x89, 0xAB, 0xCD,
                                  0xEF, 0x01, 0x23, 0x45, 0x67, 0x89, 0xAB, 0xCD, 0xEF, 0x01};

TEST(GlueSettings, BrokerFpTakesTheCommonFormsAndStoresOne) {
  for (const char* form : {kFp, "abcdef0123456789abcdef0123456789abcdef01",
                           "AB CD EF 01 23 45 67 89 AB CD EF 01 23 45 67 89 AB CD EF 01"}) {
    Settings s;
    const char* why = nullptr;
    ASSERT_TRUE(settings_set(&s, "broker_fp", form, &why)) << form << ": " << (why ? why : "");
    EXPECT_STREQ(s.broker_fp, kFp) << form;
    uint8_t got[20];
    ASSERT_TRUE(settings_fingerprint(s, got));
    EXPECT_EQ(memcmp(got, kFpBytes, 20), 0);
    char shown[80];
    ASSERT_TRUE(settings_get(s, "broker_fp", shown, sizeof(shown), &why));
    EXPECT_STREQ(shown, kFp);  // a fingerprint is public: shown, not masked
  }
  Settings s;
  const char* why = nullptr;
  ASSERT_TRUE(settings_set(&s, "broker_fp", kFp, &why));
  ASSERT_TRUE(settings_set(&s, "broker_fp", "", &why));  // empty: back to plain MQTT
  uint8_t got[20];
  EXPECT_FALSE(settings_fingerprint(s, got));
}

TEST(GlueSettings, BrokerFpRefusesWhatIsNotTwentyHexBytes) {
  const std::string sha256(64, 'a');
  for (const char* bad : {"AB:CD", "abcdef0123456789abcdef0123456789abcdef0",  // 39 digits
                          "abcdef0123456789abcdef0123456789abcdef012",           // 41 digits
                          "xbcdef0123456789abcdef0123456789abcdef01", "AB::CD:EF:01:23:45:67:89:"
                          "AB:CD:EF:01:23:45:67:89:AB:CD:EF", "AB:CD:EF:01:23:45:67:89:AB:CD:EF:01:"
                          "23:45:67:89:AB:CD:EF:01:", "sha1", sha256.c_str()}) {
    Settings s;
    const char* why = nullptr;
    EXPECT_FALSE(settings_set(&s, "broker_fp", bad, &why)) << bad;
    ASSERT_NE(why, nullptr);
    EXPECT_TRUE(std::string(why).find("broker_fp must be") == 0 ||
                std::string(why) == "value too long") << bad << ": " << why;
    EXPECT_STREQ(s.broker_fp, "") << bad;  // nothing half-set
  }
  Settings s;
  const char* why = nullptr;
  EXPECT_FALSE(settings_set(&s, "broker_fingerprint", kFp, &why));
  EXPECT_NE(std::string(why).find("broker_fp"), std::string::npos);  // the keys are listed
}

TEST(GlueSettings, BrokerFpSurvivesSaveAndLoad) {
  Board b;  // its LittleFS root
  ASSERT_TRUE(settings_mount());
  Settings s;
  const char* why = nullptr;
  ASSERT_TRUE(settings_set(&s, "broker_fp", "abcdef0123456789abcdef0123456789abcdef01", &why));
  ASSERT_TRUE(settings_save(s));
  Settings back;
  ASSERT_TRUE(settings_load(&back));
  EXPECT_STREQ(back.broker_fp, kFp);
}

void with_fp(Board& b, const char* fp) {
  std::ofstream(b.fs_path("settings.json"))
      << "{\"wifi_ssid\":\"lab\",\"wifi_pass\":\"secret\",\"broker_host\":\"broker.lan\","
         "\"broker_port\":1883,\"rig_id\":\"g1\",\"broker_fp\":\""
      << fp << "\"}";
}

TEST(GlueTls, ABrokerFpSendsMqttThroughThePinnedTls12Client) {
  Broker broker;
  Subscriber sub(broker.port(), "arcscan/v1/g1/#");
  Board b(broker.port());
  with_fp(b, "abcdef0123456789abcdef0123456789abcdef01");
  b.boot();
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "online") && sub.has("/state"); }, 5000));
  BearSSL::WiFiClientSecure* tls = BearSSL::WiFiClientSecure::last;
  ASSERT_NE(tls, nullptr);
  EXPECT_TRUE(tls->pinned());
  EXPECT_EQ(memcmp(tls->fingerprint(), kFpBytes, 20), 0);
  EXPECT_EQ(tls->min_version(), static_cast<uint32_t>(BR_TLS12));
  EXPECT_EQ(tls->max_version(), static_cast<uint32_t>(BR_TLS12));
  EXPECT_EQ(tls->connects(), 1u);  // the MQTT connection went through it
  // Commands still arrive and are answered over it.
  sub.publish("arcscan/v1/g1/cmd", "{\"id\":\"t1\",\"op\":\"ping\"}");
  EXPECT_TRUE(b.run_until([&] { return sub.has("/ack", "\"id\":\"t1\""); }, 3000));
}

TEST(GlueTls, WithoutBrokerFpTheLinkIsPlain) {
  Broker broker;
  Subscriber sub(broker.port(), "arcscan/v1/g1/#");
  Board b(broker.port());
  b.boot();
  ASSERT_TRUE(b.run_until([&] { return sub.has("/status", "online"); }, 5000));
  BearSSL::WiFiClientSecure* tls = BearSSL::WiFiClientSecure::last;
  ASSERT_NE(tls, nullptr);
  EXPECT_FALSE(tls->pinned());
  EXPECT_EQ(tls->connects(), 0u);
}

}  // namespace
