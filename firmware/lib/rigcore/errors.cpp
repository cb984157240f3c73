// Wire names of the error and fault codes, indexed by the enums in errors.h.
// Must never reorder an entry without reordering the enum: the index is the code.
#include "errors.h"

namespace rigcore {

namespace {
const char* const kErrNames[] = {
    "OK",      "E_PARSE", "E_TOO_LONG", "E_ID",   "E_OP",   "E_FIELD",  "E_TYPE",
    "E_RANGE", "E_UNHOMED", "E_ESTOP",  "E_FAULT", "E_BUSY", "E_CONFIG",
};
static_assert(sizeof(kErrNames) / sizeof(kErrNames[0]) == static_cast<int>(Err::kCount),
              "every error code has a wire name");

const char* const kFaultNames[] = {"F_NONE", "F_HOME_TIMEOUT", "F_ENDSTOP_STUCK", "F_STALL",
                                   "F_ENDSTOP_HIT"};
const char* const kFaultTexts[] = {
    "no fault",
    "endstop not found within home_timeout or the arc's travel",
    "endstop still closed after the back-off",
    "arc driver reports a stall",
    "endstop closed during a move",
};
static_assert(sizeof(kFaultNames) / sizeof(kFaultNames[0]) == static_cast<int>(Fault::kCount),
              "every fault code has a wire name");
static_assert(sizeof(kFaultTexts) / sizeof(kFaultTexts[0]) == static_cast<int>(Fault::kCount),
              "every fault code has a text");
}  // namespace

const char* err_name(Err e) {
  uint8_t i = static_cast<uint8_t>(e);
  return i < static_cast<uint8_t>(Err::kCount) ? kErrNames[i] : "E_PARSE";
}

const char* fault_name(Fault f) {
  uint8_t i = static_cast<uint8_t>(f);
  return i < static_cast<uint8_t>(Fault::kCount) ? kFaultNames[i] : "F_NONE";
}

const char* fault_text(Fault f) {
  uint8_t i = static_cast<uint8_t>(f);
  return i < static_cast<uint8_t>(Fault::kCount) ? kFaultTexts[i] : "";
}

}  // namespace rigcore
