// Stand-in for LittleFS on the ESP8266 (core 3.1.2): paths are files under a host directory;
// rename() replaces an existing target atomically, as littlefs's lfs_rename does.
#pragma once

#include "Arduino.h"

class File {
 public:
  File() = default;
  explicit File(FILE* f) : f_(f) {}
  File(File&& o) noexcept : f_(o.f_) { o.f_ = nullptr; }
  File& operator=(File&& o) noexcept {
    close();
    f_ = o.f_;
    o.f_ = nullptr;
    return *this;
  }
  ~File() { close(); }
  explicit operator bool() const { return f_ != nullptr; }
  size_t write(const uint8_t* buf, size_t n);
  size_t read(uint8_t* buf, size_t n);
  size_t size() const;
  void close();

 private:
  FILE* f_ = nullptr;
};

class FS {
 public:
  bool begin();
  File open(const char* path, const char* mode);
  bool exists(const char* path);
  bool remove(const char* path);
  bool rename(const char* from, const char* to);
};
extern FS LittleFS;
