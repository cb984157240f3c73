// The one table of wire error codes (E_*) and fault codes (F_*) that protocol/spec.md lists.
// Names only: this file must never grow logic or messages that depend on rig state.
#pragma once

#include <stdint.h>

namespace rigcore {

enum class Err : uint8_t {
  kOk = 0,
  kParse,     // not UTF-8 / not JSON / not an object / duplicate key / NaN / over the token limit
  kTooLong,   // payload over kMaxPayload bytes
  kId,        // id missing, not a string, empty, too long, bad chars
  kOp,        // op missing, not a string, or unknown
  kField,     // a field the op does not take, or a required field missing
  kType,      // a field of the wrong JSON type
  kRange,     // a value outside its limits, including non-finite numbers
  kUnhomed,   // move before homing
  kEstop,     // refused while the e-stop is latched
  kFault,     // refused while a fault is latched
  kBusy,      // refused while homing / moving / settling
  kConfig,    // set_config: unknown key or the merged config breaks a rule
  kCount
};

enum class Fault : uint8_t {
  kNone = 0,
  kHomeTimeout,   // endstop not found within home_timeout or the arc's travel
  kEndstopStuck,  // endstop still closed after the back-off
  kStall,         // the arc driver reports a stall
  kEndstopHit,    // the endstop closed during a move (lost steps or a bad limit)
  kCount
};

// Wire names, e.g. "E_RANGE"; kOk maps to "OK" (never sent).
const char* err_name(Err e);
const char* fault_name(Fault f);
// A fixed sentence for a fault event's msg.
const char* fault_text(Fault f);

}  // namespace rigcore
