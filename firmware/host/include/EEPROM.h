// Stand-in for the core's EEPROM library: one flash sector outside the filesystem, read into
// RAM by begin(), written back by commit(). Backed by one host file.
#pragma once

#include "Arduino.h"

class EEPROMClass {
 public:
  void begin(size_t size);
  uint8_t* getDataPtr() { return data_; }
  const uint8_t* getConstDataPtr() const { return data_; }
  bool commit();
  void end() { size_ = 0; }
  size_t length() const { return size_; }

 private:
  uint8_t data_[4096] = {};
  size_t size_ = 0;
};
extern EEPROMClass EEPROM;
