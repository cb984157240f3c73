// The rig state machine: what each command does in each mode, homing against the endstop,
// stall supervision, settle timing, events and the state report. Bounded work per call;
// the only waiting is comparing the injected clock against a deadline.
#include "rig.h"

#include <math.h>
#include <string.h>

namespace rigcore {

namespace {

const char* const kModeNames[] = {"unhomed", "homing", "idle", "moving",
                                  "settling", "fault", "estop"};
const char* const kReasonNames[] = {"stop", "estop", "superseded", "fault"};

uint32_t seconds_to_ms(float s) { return static_cast<uint32_t>(s * 1000.0f + 0.5f); }

Err refuse(Text& msg, const char* why, Err err) {
  msg.s(why);
  return err;
}

}  // namespace

const char* mode_name(Mode m) { return kModeNames[static_cast<uint8_t>(m)]; }

Rig::Rig(Axis& arc, Axis& table, Inputs& inputs, Sink& sink)
    : arc_(arc), table_(table), inputs_(inputs), sink_(sink), cfg_(config_defaults()) {}

void Rig::begin(const Config& cfg, uint32_t now_ms) {
  cfg_ = cfg;
  boot_ms_ = now_ms;
  mode_ = Mode::kUnhomed;
  homed_ = false;
  stopping_ = false;
  boot_sent_ = false;
  queued_ = 0;
  seq_ = 0;
  current_id_[0] = '\0';
  arc_.apply_config(cfg_);
  table_.apply_config(cfg_);
  arc_target_ = arc_.position();
  table_target_ = table_.position();
  last_state_ms_ = now_ms;
  endstop_.reset(inputs_.endstop(), now_ms);
  estop_in_.reset(inputs_.estop_switch(), now_ms);
  dirty_ = true;
}

void Rig::on_connect(uint32_t now_ms) {
  if (!boot_sent_) {
    boot_sent_ = true;
    push(EvKind::kBoot, 0, now_ms);
  }
  dirty_ = true;
  flush(now_ms);
}

bool Rig::running() const {
  return mode_ == Mode::kHoming || mode_ == Mode::kMoving || mode_ == Mode::kSettling;
}

void Rig::set_mode(Mode m) {
  if (m != mode_) {
    mode_ = m;
    dirty_ = true;
  }
}

void Rig::push(EvKind kind, uint8_t code, uint32_t now_ms) {
  if (queued_ >= kEventQueue) {
    ++dropped_;  // cannot happen with flush() after every command and loop; counted for tests
    return;
  }
  Pending& p = queue_[queued_++];
  p.kind = kind;
  p.code = code;
  memcpy(p.id, current_id_, sizeof(p.id));
  p.arc = arc_.position();
  p.table = table_.position();
  p.t_ms = uptime_ms(now_ms);
}

void Rig::rest_targets() {
  arc_target_ = arc_.position();
  table_target_ = table_.position();
  dirty_ = true;
}

Err Rig::execute(const Command& cmd, uint32_t now_ms, Text& msg) {
  switch (cmd.op) {
    case Op::kPing:
    case Op::kGetConfig:
      return Err::kOk;
    case Op::kStop:
      do_stop(now_ms);
      return Err::kOk;
    case Op::kEstop:
      do_estop(now_ms);
      return Err::kOk;
    case Op::kReset:
      if (running()) {
        msg.s("reset refused while ").s(mode_name(mode_));
        return Err::kBusy;
      }
      if (estop_in_.state) return refuse(msg, "reset refused: e-stop switch pressed", Err::kEstop);
      homed_ = false;
      current_id_[0] = '\0';
      rest_targets();
      set_mode(Mode::kUnhomed);
      return Err::kOk;
    case Op::kHome:
      if (mode_ == Mode::kEstop) return refuse(msg, "home refused: e-stop latched", Err::kEstop);
      if (mode_ == Mode::kFault) return refuse(msg, "home refused: fault latched", Err::kFault);
      if (running()) {
        msg.s("home refused while ").s(mode_name(mode_));
        return Err::kBusy;
      }
      start_home(cmd, now_ms);
      return Err::kOk;
    case Op::kMove:
      if (mode_ == Mode::kEstop) return refuse(msg, "move refused: e-stop latched", Err::kEstop);
      if (mode_ == Mode::kFault) return refuse(msg, "move refused: fault latched", Err::kFault);
      if (mode_ == Mode::kUnhomed) return refuse(msg, "move refused: not homed", Err::kUnhomed);
      if (mode_ == Mode::kHoming) return refuse(msg, "move refused while homing", Err::kBusy);
      start_move(cmd, now_ms);
      return Err::kOk;
    case Op::kSetConfig:
      if (running()) {
        msg.s("set_config refused while ").s(mode_name(mode_));
        return Err::kBusy;
      }
      return do_set_config(cmd, msg);
    case Op::kCount:
      break;
  }
  msg.s("unknown op");
  return Err::kOp;
}

void Rig::start_home(const Command& cmd, uint32_t now_ms) {
  memcpy(current_id_, cmd.id, sizeof(current_id_));
  homed_ = false;
  stopping_ = false;
  home_start_ms_ = now_ms;
  phase_ = HomePhase::kSeekFast;
  home_approach(true);
  table_.set_speed(cfg_[kTableMaxSpeed], 0);
  table_target_ = cfg_[kTableMin];
  table_.target(table_target_);
  set_mode(Mode::kHoming);
  dirty_ = true;
}

// One approach toward the endstop: fast from anywhere on the arc (its whole travel plus a
// margin, never further), or slow from just off the switch (twice the back-off).
void Rig::home_approach(bool fast) {
  float speed = fast ? cfg_[kArcHomeSpeed] : cfg_[kArcHomeSpeed] / kHomeSlowDivisor;
  float span = fast ? cfg_[kArcMax] - cfg_[kArcHome] + kHomeSeekMargin : 2.0f * cfg_[kHomeBackoff];
  arc_.set_speed(speed, cfg_[kArcAccel]);
  arc_target_ = arc_.position() - span;
  arc_.target(arc_target_);
  dirty_ = true;
}

void Rig::start_move(const Command& cmd, uint32_t now_ms) {
  if (mode_ == Mode::kMoving || mode_ == Mode::kSettling) {
    push(EvKind::kStopped, static_cast<uint8_t>(StopReason::kSuperseded), now_ms);
  }
  memcpy(current_id_, cmd.id, sizeof(current_id_));
  stopping_ = false;
  endstop_at_start_ = endstop_.state;
  if (cmd.has_arc) arc_target_ = static_cast<float>(cmd.arc);
  if (cmd.has_table) table_target_ = static_cast<float>(cmd.table);
  float speed = cmd.has_speed ? static_cast<float>(cmd.speed) : cfg_[kArcMaxSpeed];
  arc_.set_speed(speed, cfg_[kArcAccel]);
  arc_.target(arc_target_);
  table_.set_speed(cfg_[kTableMaxSpeed], 0);
  table_.target(table_target_);
  set_mode(Mode::kMoving);
  dirty_ = true;
}

void Rig::do_stop(uint32_t now_ms) {
  switch (mode_) {
    case Mode::kHoming:  // decelerates like a move; step_homing ends it unhomed at rest
    case Mode::kMoving:
      if (!stopping_) {
        stopping_ = true;
        arc_.stop();
        table_.stop();
      }
      break;
    case Mode::kSettling:
      push(EvKind::kStopped, static_cast<uint8_t>(StopReason::kStop), now_ms);
      current_id_[0] = '\0';
      rest_targets();
      set_mode(rest_mode());
      break;
    default:
      break;  // nothing moves: stop is a no-op
  }
}

void Rig::do_estop(uint32_t now_ms) {
  if (mode_ == Mode::kEstop) return;
  arc_.halt();
  table_.halt();
  if (running()) push(EvKind::kStopped, static_cast<uint8_t>(StopReason::kEstop), now_ms);
  push(EvKind::kEstop, 0, now_ms);
  current_id_[0] = '\0';
  homed_ = false;
  stopping_ = false;
  rest_targets();
  set_mode(Mode::kEstop);
}

void Rig::latch_fault(Fault f, uint32_t now_ms) {
  arc_.halt();
  table_.halt();
  if (running()) push(EvKind::kStopped, static_cast<uint8_t>(StopReason::kFault), now_ms);
  push(EvKind::kFault, static_cast<uint8_t>(f), now_ms);
  current_id_[0] = '\0';
  homed_ = false;
  stopping_ = false;
  rest_targets();
  set_mode(Mode::kFault);
}

Err Rig::do_set_config(const Command& cmd, Text& msg) {
  Config next;
  config_merge(cfg_, cmd.patch, &next);
  if (config_validate(next, msg) >= 0) return Err::kConfig;
  bool geometry = config_changes_geometry(cfg_, next);
  cfg_ = next;
  arc_.apply_config(cfg_);
  table_.apply_config(cfg_);
  if (geometry && homed_) {
    homed_ = false;
    if (mode_ == Mode::kIdle) set_mode(Mode::kUnhomed);
  }
  dirty_ = true;
  return Err::kOk;
}

void Rig::step_homing(uint32_t now_ms) {
  if (stopping_) {  // a stop: ramp down, then the rig is unhomed where it came to rest
    if (arc_.moving() || table_.moving()) return;
    stopping_ = false;
    push(EvKind::kStopped, static_cast<uint8_t>(StopReason::kStop), now_ms);
    current_id_[0] = '\0';
    rest_targets();
    set_mode(Mode::kUnhomed);
    return;
  }
  if (inputs_.arc_stalled()) return latch_fault(Fault::kStall, now_ms);
  if (now_ms - home_start_ms_ > seconds_to_ms(cfg_[kHomeTimeout])) {
    return latch_fault(Fault::kHomeTimeout, now_ms);
  }
  switch (phase_) {
    case HomePhase::kSeekFast:
    case HomePhase::kSeekSlow:
      if (endstop_.state) {
        // The switch defines the arc angle: from here on the step count means degrees. The
        // fast approach overshoots by its speed times the loop's latency; the slow one, a
        // quarter of that, sets the zero that counts.
        arc_.halt();
        arc_.set_position(cfg_[kArcHome]);
        arc_.set_speed(cfg_[kArcHomeSpeed], cfg_[kArcAccel]);
        arc_target_ = cfg_[kArcHome] + cfg_[kHomeBackoff];
        arc_.target(arc_target_);
        phase_ = phase_ == HomePhase::kSeekFast ? HomePhase::kBackoffFirst : HomePhase::kBackoff;
        dirty_ = true;
      } else if (!arc_.moving()) {
        latch_fault(Fault::kHomeTimeout, now_ms);  // the whole travel without the endstop
      }
      return;
    case HomePhase::kBackoffFirst:
      if (arc_.moving()) return;
      if (endstop_.state) return latch_fault(Fault::kEndstopStuck, now_ms);
      phase_ = HomePhase::kSeekSlow;
      home_approach(false);
      return;
    case HomePhase::kBackoff:
      break;
  }
  if (arc_.moving() || table_.moving()) return;
  if (endstop_.state) return latch_fault(Fault::kEndstopStuck, now_ms);
  homed_ = true;
  push(EvKind::kHomed, 0, now_ms);
  current_id_[0] = '\0';
  set_mode(Mode::kIdle);
}

void Rig::step_moving(uint32_t now_ms) {
  // The endstop sits below arc_min: closing during a move means lost steps or bad limits.
  // A move that starts on it (a jog off the switch) may leave it, never drive further in.
  if (endstop_.state && (!endstop_at_start_ || arc_target_ < arc_.position())) {
    return latch_fault(Fault::kEndstopHit, now_ms);
  }
  if (mode_ == Mode::kMoving) {
    if (inputs_.arc_stalled()) return latch_fault(Fault::kStall, now_ms);
    if (arc_.moving() || table_.moving()) return;
    if (stopping_) {
      stopping_ = false;
      push(EvKind::kStopped, static_cast<uint8_t>(StopReason::kStop), now_ms);
      current_id_[0] = '\0';
      rest_targets();
      set_mode(rest_mode());
      return;
    }
    settle_start_ms_ = now_ms;
    set_mode(Mode::kSettling);
    return;
  }
  if (now_ms - settle_start_ms_ >= seconds_to_ms(cfg_[kSettleTime])) {
    push(EvKind::kArrived, 0, now_ms);
    current_id_[0] = '\0';
    set_mode(rest_mode());
  }
}

void Rig::loop(uint32_t now_ms) {
  work_ = 0;
  arc_.run(now_ms);
  table_.run(now_ms);
  work_ += 2;
  endstop_.update(inputs_.endstop(), now_ms);
  estop_in_.update(inputs_.estop_switch(), now_ms);
  if (estop_in_.state && mode_ != Mode::kEstop) {
    do_estop(now_ms);  // the switch already cut the driver; the firmware follows
    ++work_;
  } else if (mode_ == Mode::kHoming) {
    step_homing(now_ms);
    ++work_;
  } else if (mode_ == Mode::kMoving || mode_ == Mode::kSettling) {
    step_moving(now_ms);
    ++work_;
  }
  if (!dirty_) {
    float period_s = running() ? 1.0f / cfg_[kStateHz] : cfg_[kHeartbeat];
    if (now_ms - last_state_ms_ >= seconds_to_ms(period_s)) dirty_ = true;
  }
  flush(now_ms);
  if (work_ > max_work_) max_work_ = work_;
}

void Rig::flush(uint32_t now_ms) {
  for (uint8_t i = 0; i < queued_; ++i) {
    publish_event(queue_[i]);
    ++work_;
  }
  queued_ = 0;
  if (dirty_) {
    publish_state(now_ms);
    ++work_;
  }
}

void Rig::publish_event(const Pending& p) {
  static const char* const kEvNames[] = {"boot", "homed", "arrived", "stopped", "estop", "fault"};
  Text t(out_, sizeof(out_));
  t.s("{\"ev\":").json_str(kEvNames[static_cast<uint8_t>(p.kind)]);
  switch (p.kind) {
    case EvKind::kBoot:
      t.s(",\"fw\":").json_str(kFirmwareVersion);
      break;
    case EvKind::kHomed:
    case EvKind::kArrived:
    case EvKind::kStopped:
      t.s(",\"id\":").json_str(p.id);
      if (p.kind == EvKind::kStopped) t.s(",\"reason\":").json_str(kReasonNames[p.code]);
      t.s(",\"arc\":").num(p.arc).s(",\"table\":").num(p.table);
      break;
    case EvKind::kEstop:
      break;
    case EvKind::kFault: {
      Fault f = static_cast<Fault>(p.code);
      t.s(",\"code\":").json_str(fault_name(f)).s(",\"msg\":").json_str(fault_text(f));
      break;
    }
  }
  t.s(",\"t_ms\":").u32(p.t_ms).c('}');
  sink_.publish(Topic::kEvent, t.c_str(), t.size());
}

void Rig::publish_state(uint32_t now_ms) {
  Text t(out_, sizeof(out_));
  t.s("{\"seq\":").u32(seq_++).s(",\"mode\":").json_str(mode_name(mode_));
  t.s(",\"arc\":").num(arc_.position()).s(",\"table\":").num(table_.position());
  t.s(",\"arc_target\":").num(arc_target_).s(",\"table_target\":").num(table_target_);
  t.s(",\"homed\":").s(homed_ ? "true" : "false").s(",\"fw\":").json_str(kFirmwareVersion);
  t.s(",\"uptime_ms\":").u32(uptime_ms(now_ms)).s(",\"rssi\":").i32(rssi_).c('}');
  sink_.publish(Topic::kState, t.c_str(), t.size());
  last_state_ms_ = now_ms;
  dirty_ = false;
}

Err Rig::jog(bool arc, float delta, uint32_t now_ms, Text& msg) {
  if (mode_ == Mode::kEstop) return refuse(msg, "jog refused: e-stop latched", Err::kEstop);
  if (mode_ == Mode::kFault) return refuse(msg, "jog refused: fault latched", Err::kFault);
  if (running()) {
    msg.s("jog refused while ").s(mode_name(mode_));
    return Err::kBusy;
  }
  Command c;
  memset(&c, 0, sizeof(c));
  memcpy(c.id, "console", 8);
  c.op = Op::kMove;
  float from = arc ? arc_.position() : table_.position();
  float to = from + delta;
  ConfigKey lo = arc ? kArcMin : kTableMin, hi = arc ? kArcMax : kTableMax;
  if (arc && !homed_) {
    if (fabsf(delta) > kJogUnhomedMax) {
      msg.s("unhomed: arc jog at most ").num(kJogUnhomedMax).s(" deg");
      return Err::kRange;
    }
  } else if (!(to >= cfg_[lo] && to <= cfg_[hi])) {
    msg.s(arc ? "arc " : "table ").num(to).s(" outside [").num(cfg_[lo]).s(", ").num(cfg_[hi]).c(']');
    return Err::kRange;
  }
  if (arc) {
    c.has_arc = true;
    c.arc = to;
  } else {
    c.has_table = true;
    c.table = to;
  }
  if (!homed_) {  // the targets of an unhomed rig are wherever it stands
    arc_target_ = arc_.position();
    table_target_ = table_.position();
  }
  start_move(c, now_ms);
  return Err::kOk;
}

void Rig::write_config(Text& out) const {
  out.c('{');
  for (int k = 0; k < kConfigKeyCount; ++k) {
    if (k) out.c(',');
    out.json_str(kConfigKeys[k].name).c(':').num(cfg_.v[k]);
  }
  out.c('}');
}

}  // namespace rigcore
