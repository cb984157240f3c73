// The serial console for bring-up and provisioning: line based, one reply per command that
// starts with `ok` or `error:` (multi-line replies end with a line `ok`); lines starting with
// `#` are log lines, never replies. Never blocks; refuses what could stall motion.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "adapters.h"
#include "rig.h"
#include "settings.h"

struct LinkStatus {
  enum State : uint8_t { kNotSet, kDown, kTrying, kUp };
  State wifi = kNotSet;
  int32_t rssi = 0;
  State mqtt = kNotSet;
  int mqtt_state = 0;
  uint32_t dropped = 0;
  uint32_t refused_writes = 0;
};

class Console {
 public:
  static constexpr size_t kLineMax = 127;  // chars of one command line

  Console(Settings& settings, rigcore::Rig& rig, BoardInputs& inputs, LinkStatus (*link)())
      : settings_(settings), rig_(rig), inputs_(inputs), link_(link) {}
  // Reads what the serial port has and runs each complete line.
  void step(uint32_t now_ms);
  // One command line, without its line ending (public for the host build's tests).
  void run_line(char* line, uint32_t now_ms);

 private:
  void status();
  void rig_command(rigcore::Op op, uint32_t now_ms);
  void jog(const char* axis, const char* deg, uint32_t now_ms);

  Settings& settings_;
  rigcore::Rig& rig_;
  BoardInputs& inputs_;
  LinkStatus (*link_)();
  char line_[kLineMax + 1];
  size_t len_ = 0;
  bool too_long_ = false;
};
