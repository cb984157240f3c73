// The serial console of the glue: every reply starts with ok or error:, multi-line replies end
// with a line ok, a blank line does nothing, an over-long line is refused, save and reboot are
// refused while an axis moves, settings persist by rename only; the servo attaches at its
// parked pulse; the calibration survives a rewrite of the filesystem (uploadfs).
#include <gtest/gtest.h>
#include <sys/stat.h>

#include <Servo.h>

#include <fstream>
#include <sstream>

#include "codec.h"
#include "glue_harness.h"
#include "hostsim.h"
#include "settings.h"

namespace {

using gluetest::Board;

std::vector<std::string> lines(const std::string& out) {
  std::vector<std::string> v;
  std::istringstream in(out);
  std::string l;
  while (std::getline(in, l)) {
    if (!l.empty() && l.back() == '\r') l.pop_back();
    if (!l.empty()) v.push_back(l);
  }
  return v;
}

bool starts(const std::string& s, const std::string& p) { return s.compare(0, p.size(), p) == 0; }

std::string slurp(const std::string& path) {
  std::ifstream f(path);
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}

TEST(GlueConsole, MultiLineRepliesEndWithOkAndSingleRepliesStartWithOkOrError) {
  Board b;
  b.boot();
  for (const char* cmd : {"help", "status", "show"}) {
    auto l = lines(b.console(cmd));
    ASSERT_GE(l.size(), 2u) << cmd;
    EXPECT_EQ(l.back(), "ok") << cmd;
  }
  auto st = lines(b.console("status"));
  std::string all;
  for (auto& l : st) all += l + "\n";
  for (const char* field : {"mode: unhomed", "homed: no", "arc: ", "table: ", "endstop: open",
                            "estop: released", "wifi: ", "mqtt: "}) {
    EXPECT_NE(all.find(field), std::string::npos) << field << " missing in\n" << all;
  }
  for (const char* cmd : {"get rig_id", "get wifi_pass", "set rig_id bench-2", "bogus", "get",
                          "get nope", "set broker_port 99999", "set broker_port 12ab",
                          "jog", "jog arc", "jog arc x", "jog nose 3"}) {
    auto l = lines(b.console(cmd));
    ASSERT_EQ(l.size(), 1u) << cmd;
    EXPECT_TRUE(starts(l[0], "ok") || starts(l[0], "error: ")) << cmd << ": " << l[0];
  }
  EXPECT_EQ(lines(b.console("get rig_id"))[0], "ok bench-2");
  EXPECT_EQ(lines(b.console("get wifi_pass"))[0], "ok (set)");  // secrets never echo
  EXPECT_TRUE(starts(lines(b.console("set broker_port 12ab"))[0], "error: "));
  EXPECT_TRUE(starts(lines(b.console("bogus"))[0], "error: unknown command"));
}

TEST(GlueConsole, ABlankLineDoesNothingAndAnOverlongLineIsRefused) {
  Board b;
  b.boot();
  b.console("");
  EXPECT_EQ(b.console(""), "");
  EXPECT_EQ(b.console("   "), "");
  EXPECT_EQ(b.console("\r"), "");
  auto l = lines(b.console("set wifi_ssid " + std::string(300, 'x')));
  ASSERT_EQ(l.size(), 1u);
  EXPECT_TRUE(starts(l[0], "error: line too long")) << l[0];
  EXPECT_EQ(lines(b.console("get wifi_ssid"))[0], "ok lab");  // nothing of it was applied
}

TEST(GlueConsole, SaveAndRebootAreRefusedWhileAnAxisMoves) {
  Board b;
  b.boot();
  hostsim::set_restart_handler([] { throw std::runtime_error("restart"); });
  EXPECT_EQ(lines(b.console("jog arc 8"))[0], "ok jog arc 8");
  EXPECT_TRUE(starts(lines(b.console("save"))[0], "error: busy"));
  EXPECT_TRUE(starts(lines(b.console("reboot"))[0], "error: busy"));
  EXPECT_EQ(hostsim::restarts(), 0u);
  b.run(3000);  // the jog ends
  EXPECT_EQ(lines(b.console("save"))[0], "ok saved");
  hostsim::serial_feed("reboot\n");
  EXPECT_THROW(b.run(5), std::runtime_error);
  EXPECT_EQ(hostsim::restarts(), 1u);
}

TEST(GlueConsole, SaveReplacesTheSettingsFileByRename) {
  Board b;
  b.boot();
  struct stat before;
  ASSERT_EQ(stat(b.fs_path("settings.json").c_str(), &before), 0);
  b.console("set rig_id bench-3");
  ASSERT_EQ(lines(b.console("save"))[0], "ok saved");
  struct stat after;
  ASSERT_EQ(stat(b.fs_path("settings.json").c_str(), &after), 0);
  EXPECT_NE(before.st_ino, after.st_ino);  // a new file renamed over the old, not rewritten
  EXPECT_NE(slurp(b.fs_path("settings.json")).find("\"rig_id\":\"bench-3\""), std::string::npos);
  EXPECT_NE(stat(b.fs_path("settings.json.tmp").c_str(), &after), 0);
}

TEST(GlueBoot, TheServoAttachesAtItsParkedPulse) {
  Board b;
  b.boot();
  b.run(100);
  size_t n = 0;
  const int* pulses = Servo::history(&n);
  ASSERT_GE(n, 1u);
  EXPECT_EQ(pulses[0], 500);  // servo_min_us: table 0, never the library's 1500 first
  for (size_t i = 0; i < n; ++i) EXPECT_EQ(pulses[i], 500) << i;
}

TEST(GlueBoot, TheCalibrationSurvivesARewriteOfTheFilesystem) {
  Board b;
  b.boot();
  const char* cal = R"({"settle_time":0.75,"table_trim":2.5})";
  ASSERT_TRUE(rig_config_save(cal, strlen(cal)));
  // uploadfs: the filesystem image replaces every file; the EEPROM sector is not in it.
  ASSERT_EQ(remove(b.fs_path("rig-config.json").c_str()), 0);
  rigcore::Codec codec;
  rigcore::Config c = rig_config_load(codec);
  EXPECT_FLOAT_EQ(c[rigcore::kSettleTime], 0.75f);
  EXPECT_FLOAT_EQ(c[rigcore::kTableTrim], 2.5f);
  // A torn EEPROM record (power cut mid-commit) falls back to the file.
  ASSERT_TRUE(rig_config_save(cal, strlen(cal)));
  std::fstream e(b.eeprom_path(), std::ios::in | std::ios::out | std::ios::binary);
  e.seekp(20);
  e.put('#');
  e.close();
  c = rig_config_load(codec);
  EXPECT_FLOAT_EQ(c[rigcore::kSettleTime], 0.75f);
}

}  // namespace
