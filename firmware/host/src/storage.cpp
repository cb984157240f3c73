// LittleFS and EEPROM over host files, with the semantics the firmware relies on: open()
// modes "r"/"w", rename() replacing its target atomically (POSIX rename, as lfs_rename), one
// EEPROM sector written whole by commit().
#include <stdio.h>
#include <sys/stat.h>

#include <string>

#include "EEPROM.h"
#include "LittleFS.h"
#include "hostsim.h"

namespace {
std::string g_root;
std::string g_eeprom_path;

std::string host_path(const char* path) { return g_root + (path[0] == '/' ? "" : "/") + path; }
}  // namespace

namespace hostsim {
void fs_set_root(const char* dir) { g_root = dir; }
void eeprom_set_path(const char* path) { g_eeprom_path = path; }
}  // namespace hostsim

FS LittleFS;
EEPROMClass EEPROM;

size_t File::write(const uint8_t* buf, size_t n) { return f_ ? fwrite(buf, 1, n, f_) : 0; }
size_t File::read(uint8_t* buf, size_t n) { return f_ ? fread(buf, 1, n, f_) : 0; }
size_t File::size() const {
  if (!f_) return 0;
  struct stat st;
  return fstat(fileno(f_), &st) == 0 ? static_cast<size_t>(st.st_size) : 0;
}
void File::close() {
  if (f_) fclose(f_);
  f_ = nullptr;
}

bool FS::begin() {
  struct stat st;
  return !g_root.empty() && stat(g_root.c_str(), &st) == 0 && S_ISDIR(st.st_mode);
}
File FS::open(const char* path, const char* mode) {
  if (g_root.empty()) return File();
  const char* m = mode[0] == 'w' ? "wb" : mode[0] == 'a' ? "ab" : "rb";
  return File(fopen(host_path(path).c_str(), m));
}
bool FS::exists(const char* path) {
  struct stat st;
  return !g_root.empty() && stat(host_path(path).c_str(), &st) == 0;
}
bool FS::remove(const char* path) { return !g_root.empty() && ::remove(host_path(path).c_str()) == 0; }
bool FS::rename(const char* from, const char* to) {
  return !g_root.empty() && ::rename(host_path(from).c_str(), host_path(to).c_str()) == 0;
}

void EEPROMClass::begin(size_t size) {
  size_ = size <= sizeof(data_) ? size : sizeof(data_);
  memset(data_, 0xFF, sizeof(data_));  // erased flash reads as 0xFF
  if (g_eeprom_path.empty()) return;
  FILE* f = fopen(g_eeprom_path.c_str(), "rb");
  if (!f) return;
  size_t n = fread(data_, 1, size_, f);
  (void)n;
  fclose(f);
}
bool EEPROMClass::commit() {
  if (g_eeprom_path.empty() || size_ == 0) return false;
  FILE* f = fopen(g_eeprom_path.c_str(), "wb");
  if (!f) return false;
  bool ok = fwrite(data_, 1, size_, f) == size_;
  return fclose(f) == 0 && ok;
}
