// The loop side of the step generator: speeds in steps/s turned into the timer's fixed point,
// and requests posted to the mailbox the timer drains. Never waits for the timer.
#include "stepgen.h"

#include <math.h>

namespace rigcore {

namespace {

constexpr float kTwo32 = 4294967296.0f;
constexpr float kTick = static_cast<float>(kStepTickHz);

uint32_t to_q32(float steps_per_tick) {
  float q = steps_per_tick * kTwo32;
  if (!(q >= 1.0f)) return 1;  // NaN or tiny: the slowest speed there is, never zero
  if (q >= kTwo32 - 256.0f) return 0xFFFFFF00u;
  return static_cast<uint32_t>(q);
}

}  // namespace

void StepGen::post(const Request& r) {
  if (head_ - tail_ >= kMailbox) {
    ++dropped_;
    return;
  }
  box_[head_ % kMailbox] = r;
  __atomic_signal_fence(__ATOMIC_SEQ_CST);  // the slot is written before head_ says so
  head_ = head_ + 1;  // publish after the slot is complete: the timer reads up to head_
  last_kind_ = r.kind;
}

void StepGen::move_to(int32_t target, float steps_per_s, float steps_per_s2) {
  if (steps_per_s > kMaxStepRate) steps_per_s = kMaxStepRate;
  Request r;
  r.kind = Kind::kMove;
  r.target = target;
  r.vmax = to_q32(steps_per_s / kTick);
  float a = steps_per_s2 / (kTick * kTick);
  r.accel = to_q32(a);
  // Keeps 2 * accel * distance inside 64 bits for any arc (1e6 steps/s^2 is far above any
  // config the bounds allow).
  constexpr uint32_t kAccelCap = 1u << 24;
  if (r.accel > kAccelCap) r.accel = kAccelCap;
  // Braking from this speed takes about one step: slower than that a ramp only wastes time.
  uint32_t vmin = to_q32(sqrtf(2.0f * (a > 0 ? a : 0)));
  r.vmin = vmin < r.vmax ? vmin : r.vmax;
  post(r);
}

void StepGen::stop() {
  Request r = {Kind::kStop, 0, 0, 0, 0};
  post(r);
}

void StepGen::halt() {
  Request r = {Kind::kHalt, 0, 0, 0, 0};
  post(r);
}

void StepGen::set_position(int32_t steps) {
  Request r = {Kind::kSetPosition, steps, 0, 0, 0};
  post(r);
  posted_pos_ = steps;
  posted_pos_seq_ = head_;
}

int32_t StepGen::position() const {
  // Until the timer has taken a new count, the loop already means the new one.
  if (posted_pos_seq_ != 0 && static_cast<int32_t>(tail_ - posted_pos_seq_) < 0) {
    return posted_pos_;
  }
  return pos_;
}

bool StepGen::moving() const {
  if (tail_ != head_) {
    // Not taken yet: the last request says what the loop expects.
    if (last_kind_ == Kind::kMove) return true;
    if (last_kind_ != Kind::kStop) return false;
  }
  return busy_;
}

}  // namespace rigcore
