// Stage 3: the rig state machine (unhomed -> homing -> idle <-> moving -> settling, fault and
// estop latched), homing, supervision, events and state reports. It never blocks: one loop()
// call does at most kMaxLoopWork units of work and never waits for anything.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "codec.h"
#include "config.h"
#include "errors.h"
#include "hal.h"
#include "text.h"

namespace rigcore {

constexpr const char* kFirmwareVersion = "1.0.0";
// Events one command or one loop step can cause (stopped + estop/fault), with room to spare.
constexpr int kEventQueue = 4;
// Bytes of one event or state payload, NUL included (a state is about 200).
constexpr size_t kOutMax = 320;
// Homing's first, fast approach seeks at most the arc's travel (arc_max - arc_home) plus this;
// the second approaches at a quarter of arc_home_speed, at most twice home_backoff.
constexpr float kHomeSeekMargin = 10.0f;
constexpr float kHomeSlowDivisor = 4.0f;
// An input (endstop, e-stop switch) counts as changed once it has read the same for this long.
constexpr uint32_t kDebounceMs = 2;
// A console jog before homing moves the arc at most this far (bring-up: which way is up?).
constexpr float kJogUnhomedMax = 10.0f;
// Work units per loop(): two axis runs, one transition, the queued events, one state report.
constexpr uint8_t kMaxLoopWork = 2 + 1 + kEventQueue + 1;

enum class Mode : uint8_t { kUnhomed, kHoming, kIdle, kMoving, kSettling, kFault, kEstop };
const char* mode_name(Mode m);

enum class StopReason : uint8_t { kStop, kEstop, kSuperseded, kFault };

class Rig {
 public:
  Rig(Axis& arc, Axis& table, Inputs& inputs, Sink& sink);

  // Power-up with an already validated config; uptime counts from now_ms.
  void begin(const Config& cfg, uint32_t now_ms);
  // The transport (re)connected: one boot event after power-up, and the current state.
  void on_connect(uint32_t now_ms);
  // Advance motion, supervision and reports to now_ms. Call as often as possible.
  void loop(uint32_t now_ms);
  // Runs a decoded command (spec steps 9-10). Events it causes wait until flush().
  Err execute(const Command& cmd, uint32_t now_ms, Text& msg);
  // Publish queued events, then the state if it changed.
  void flush(uint32_t now_ms);
  // Console jog: one axis by delta degrees from where it is. Homed (idle): a move with the
  // limits of any move, events under id "console". Unhomed: the arc at most kJogUnhomedMax.
  Err jog(bool arc, float delta, uint32_t now_ms, Text& msg);

  void write_config(Text& out) const;
  const Config& config() const { return cfg_; }
  Mode mode() const { return mode_; }
  bool homed() const { return homed_; }
  float arc_position() const { return arc_.position(); }
  float table_position() const { return table_.position(); }
  bool endstop() const { return endstop_.state; }
  // The device must not block (e.g. reconnect) while this is true.
  bool axes_moving() const { return arc_.moving() || table_.moving(); }
  uint32_t uptime_ms(uint32_t now_ms) const { return now_ms - boot_ms_; }
  void set_rssi(int rssi) { rssi_ = rssi; }
  uint8_t last_loop_work() const { return work_; }
  uint8_t max_loop_work() const { return max_work_; }
  uint32_t events_dropped() const { return dropped_; }
  uint32_t state_seq() const { return seq_; }

 private:
  enum class EvKind : uint8_t { kBoot, kHomed, kArrived, kStopped, kEstop, kFault };
  enum class HomePhase : uint8_t { kSeekFast, kBackoffFirst, kSeekSlow, kBackoff };
  struct Debounced {
    bool state = false;
    bool raw = false;
    uint32_t since = 0;
    void reset(bool level, uint32_t now_ms) {
      state = raw = level;
      since = now_ms;
    }
    void update(bool level, uint32_t now_ms) {
      if (level != raw) {
        raw = level;
        since = now_ms;
      }
      if (raw != state && now_ms - since >= kDebounceMs) state = raw;
    }
  };
  struct Pending {
    EvKind kind;
    uint8_t code;  // StopReason or Fault
    char id[kIdMax + 1];
    float arc;
    float table;
    uint32_t t_ms;
  };

  bool running() const;
  void set_mode(Mode m);
  void push(EvKind kind, uint8_t code, uint32_t now_ms);
  void start_home(const Command& cmd, uint32_t now_ms);
  void start_move(const Command& cmd, uint32_t now_ms);
  void do_stop(uint32_t now_ms);
  void do_estop(uint32_t now_ms);
  void latch_fault(Fault f, uint32_t now_ms);
  Err do_set_config(const Command& cmd, Text& msg);
  void step_homing(uint32_t now_ms);
  void home_approach(bool fast);
  Mode rest_mode() const { return homed_ ? Mode::kIdle : Mode::kUnhomed; }
  void step_moving(uint32_t now_ms);
  void publish_event(const Pending& p);
  void publish_state(uint32_t now_ms);
  void rest_targets();

  Axis& arc_;
  Axis& table_;
  Inputs& inputs_;
  Sink& sink_;
  Config cfg_;
  Mode mode_ = Mode::kUnhomed;
  HomePhase phase_ = HomePhase::kSeekFast;
  Debounced endstop_;
  Debounced estop_in_;
  bool endstop_at_start_ = false;  // the move began on the endstop (a jog off it)
  bool homed_ = false;
  bool stopping_ = false;
  bool boot_sent_ = false;
  bool dirty_ = true;
  char current_id_[kIdMax + 1] = {0};
  float arc_target_ = 0;
  float table_target_ = 0;
  uint32_t boot_ms_ = 0;
  uint32_t home_start_ms_ = 0;
  uint32_t settle_start_ms_ = 0;
  uint32_t last_state_ms_ = 0;
  uint32_t seq_ = 0;
  int rssi_ = 0;
  Pending queue_[kEventQueue];
  uint8_t queued_ = 0;
  uint32_t dropped_ = 0;
  uint8_t work_ = 0;
  uint8_t max_work_ = 0;
  char out_[kOutMax];
};

}  // namespace rigcore
