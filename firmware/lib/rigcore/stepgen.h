// Stage 4b: the arc's step pulses. A fixed-rate step generator that a timer interrupt ticks
// (kStepTickHz): trapezoidal ramps in integer fixed point, one pulse per tick at most, so the
// step train never depends on how late the main loop runs. tick() never blocks, allocates or
// touches floating point; everything the main loop asks for travels through a small mailbox.
#pragma once

#include <stdint.h>

namespace rigcore {

// The timer rate. A step pulse is high for one tick and low for at least one, so a pulse is
// kStepTickUs wide (DRV8825 needs 1.9 us, A4988 1 us, TMC2208 0.1 us) and direction changes
// are set up a whole tick before the next edge (DRV8825 needs 650 ns).
constexpr uint32_t kStepTickHz = 20000;
constexpr uint32_t kStepTickUs = 1000000 / kStepTickHz;
// Steps per second the generator is allowed to run at: a quarter of the tick rate, so a step
// lands at most one tick (25 % of a period at this rate) away from its ideal time.
constexpr float kMaxStepRate = 5000.0f;
static_assert(kMaxStepRate * 2 <= kStepTickHz, "a pulse needs a high and a low tick");

// What one tick asks of the pins, applied in this order: fall, direction, rise.
enum StepOut : uint8_t {
  kStepNone = 0,
  kStepRise = 1,     // drive STEP high (the step happens on this edge)
  kStepFall = 2,     // drive STEP low
  kDirChange = 4,    // drive DIR to forward() (never in the same tick as a rise)
  // A rise never follows a rise in the next tick: the speed is at most half a step per tick.
};

class StepGen {
 public:
  enum class Kind : uint8_t { kMove, kStop, kHalt, kSetPosition };
  struct Request {
    Kind kind;
    int32_t target;  // kMove: goal in steps; kSetPosition: the new count
    uint32_t vmax;   // kMove: steps per tick, 0.32 fixed point
    uint32_t accel;  // kMove: steps per tick per tick, 0.32 fixed point
    uint32_t vmin;   // kMove: the slowest speed of a ramp, so a move always finishes
  };

  // --- main loop side -------------------------------------------------------------------
  // Speeds in steps/s and steps/s^2; the rate is capped at kMaxStepRate.
  void move_to(int32_t target, float steps_per_s, float steps_per_s2);
  void stop();                        // decelerate to rest
  void halt();                        // stop on this tick, no ramp
  void set_position(int32_t steps);   // redefine the count (at rest)
  // The count as the loop last asked for it or the timer last made it.
  int32_t position() const;
  // True from a move request until the generator is at rest again.
  bool moving() const;
  // Requests dropped because the mailbox was full (never with one loop feeding it).
  uint32_t dropped() const { return dropped_; }

  // --- timer side -----------------------------------------------------------------------
  // One timer period. Always inlined, so it runs from wherever the interrupt handler lives
  // (IRAM on the ESP8266, where flash code may not run inside an interrupt).
  __attribute__((always_inline)) inline uint8_t tick();
  bool forward() const { return dir_ > 0; }
  uint32_t steps_made() const { return steps_made_; }

 private:
  static constexpr uint32_t kMailbox = 8;  // requests between two ticks, at most ~3 per loop
  void post(const Request& r);
  __attribute__((always_inline)) inline void take(const Request& r);

  // Mailbox: the loop writes slot [head % kMailbox] then bumps head; the timer reads up to head.
  Request box_[kMailbox] = {};
  volatile uint32_t head_ = 0;
  volatile uint32_t tail_ = 0;
  // Loop-side view of what it asked, for reads before the timer has taken it.
  int32_t posted_pos_ = 0;
  uint32_t posted_pos_seq_ = 0;  // head after the last kSetPosition (0: none pending)
  Kind last_kind_ = Kind::kHalt;
  uint32_t dropped_ = 0;

  // Timer-side state. pos_ and busy_ are read by the loop (aligned 32-bit / byte reads).
  volatile int32_t pos_ = 0;
  volatile bool busy_ = false;
  volatile uint32_t steps_made_ = 0;
  int32_t target_ = 0;
  uint32_t v_ = 0;
  uint32_t vmax_ = 0;
  uint32_t accel_ = 1;
  uint32_t vmin_ = 1;
  uint32_t phase_ = 0;
  int8_t dir_ = 1;
  bool stopping_ = false;
  bool high_ = false;
};

inline void StepGen::take(const Request& r) {
  switch (r.kind) {
    case Kind::kMove:
      target_ = r.target;
      vmax_ = r.vmax;
      accel_ = r.accel;
      vmin_ = r.vmin;
      stopping_ = false;
      break;
    case Kind::kStop:
      stopping_ = v_ != 0;
      if (!stopping_) {
        target_ = pos_;
        busy_ = false;
      }
      break;
    case Kind::kHalt:
      v_ = 0;
      phase_ = 0;
      target_ = pos_;
      stopping_ = false;
      busy_ = false;
      break;
    case Kind::kSetPosition:
      v_ = 0;
      phase_ = 0;
      pos_ = r.target;
      target_ = r.target;
      stopping_ = false;
      busy_ = false;
      break;
  }
}

inline uint8_t StepGen::tick() {
  while (tail_ != head_) {
    __atomic_signal_fence(__ATOMIC_SEQ_CST);  // read the slot only after head_ said so
    take(box_[tail_ % kMailbox]);
    tail_ = tail_ + 1;
  }
  uint8_t out = kStepNone;
  if (high_) {  // the pulse ends after one tick; the phase still advances in this tick
    high_ = false;
    out = kStepFall;
  }
  if (v_ == 0) {
    if (stopping_) {
      stopping_ = false;
      target_ = pos_;
    }
    if (pos_ == target_) {
      busy_ = false;
      return out;
    }
    busy_ = true;
    int8_t want = target_ > pos_ ? 1 : -1;
    if (want != dir_) {
      dir_ = want;
      return out | kDirChange;  // STEP is low by now; the next step comes a tick later
    }
  }
  int32_t ahead = (target_ - pos_) * dir_;  // steps left in the direction of travel
  if (stopping_ || ahead <= 0) {
    v_ = v_ > accel_ ? v_ - accel_ : 0;  // overshoot or stop: brake to rest, then turn
  } else if ((static_cast<uint64_t>(v_) * v_ >> 32) >=
             2 * static_cast<uint64_t>(accel_) * static_cast<uint32_t>(ahead)) {
    // v^2 / 2a reaches the target: brake, but never below the speed that still arrives.
    v_ = v_ > accel_ + vmin_ ? v_ - accel_ : vmin_;
  } else if (v_ < vmax_) {
    v_ = vmax_ - v_ > accel_ ? v_ + accel_ : vmax_;
  } else if (v_ > vmax_) {
    v_ = v_ - vmax_ > accel_ ? v_ - accel_ : vmax_;
  }
  if (v_ == 0) return out;
  uint32_t before = phase_;
  phase_ += v_;
  if (phase_ < before) {  // the phase wrapped: one step is due
    pos_ = pos_ + dir_;
    steps_made_ = steps_made_ + 1;
    high_ = true;
    out |= kStepRise;
    if (pos_ == target_ && !stopping_ && v_ <= 2 * vmin_) {
      v_ = 0;  // arrived on the ramp's last step
      phase_ = 0;
    }
  }
  return out;
}

}  // namespace rigcore
