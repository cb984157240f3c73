// Stand-in for ArduinoOTA: configured like the real one, never receives an update.
#pragma once

#include "Arduino.h"

typedef enum { OTA_AUTH_ERROR, OTA_BEGIN_ERROR, OTA_CONNECT_ERROR, OTA_RECEIVE_ERROR, OTA_END_ERROR } ota_error_t;

class ArduinoOTAClass {
 public:
  void setHostname(const char*) {}
  void setPassword(const char*) {}
  void onStart(void (*fn)()) { start_ = fn; }
  void onError(void (*fn)(ota_error_t)) { error_ = fn; }
  void begin() { begun_ = true; }
  void handle() {}

 private:
  void (*start_)() = nullptr;
  void (*error_)(ota_error_t) = nullptr;
  bool begun_ = false;
};
extern ArduinoOTAClass ArduinoOTA;
