// Harness for tests of the firmware glue in the host build: a private mosquitto on a free
// loopback port, a libmosquitto subscriber that records what the rig publishes, and a driver
// that runs the firmware's loop() one simulated millisecond at a time. The glue's globals are
// one board per process: ctest runs every test in a process of its own.
#pragma once

#include <mosquitto.h>

#include <atomic>
#include <chrono>
#include <functional>
#include <mutex>
#include <string>
#include <vector>

void setup();
void loop();

namespace gluetest {

struct Received {
  std::string topic;
  std::string payload;
  bool retained;
};

class Broker {
 public:
  Broker();   // starts mosquitto (fails the test if it cannot)
  ~Broker();  // stops it
  uint16_t port() const { return port_; }

 private:
  int pid_ = -1;
  uint16_t port_ = 0;
  std::string dir_;
};

class Subscriber {
 public:
  Subscriber(uint16_t port, const std::string& topic);
  ~Subscriber();
  void publish(const std::string& topic, const std::string& payload);
  std::vector<Received> messages();
  size_t count(const std::string& topic_suffix, const std::string& payload_part = "");
  bool has(const std::string& topic_suffix, const std::string& payload_part = "") {
    return count(topic_suffix, payload_part) > 0;
  }
  std::string last(const std::string& topic_suffix);
  void clear();

 private:
  static void on_message(mosquitto*, void* self, const mosquitto_message* m);
  mosquitto* m_ = nullptr;
  std::mutex mu_;
  std::vector<Received> got_;
  std::atomic<bool> subscribed_{false};
};

// A board in a temporary directory: LittleFS root, EEPROM file, settings for Wi-Fi + broker.
class Board {
 public:
  explicit Board(uint16_t broker_port = 0, uint32_t assoc_ms = 200);
  ~Board();
  void boot();  // setup()
  // One millisecond of rig time, then one loop(); returns the simulated time loop() waited.
  uint64_t step();
  // Steps until pred() holds or max_ms of rig time passed (then up to 3 s of wall time more);
  // a short wall pause every few steps lets real broker traffic arrive.
  bool run_until(const std::function<bool()>& pred, uint32_t max_ms);
  void run(uint32_t ms);  // exactly ms steps
  std::string console(const std::string& line);  // feeds a line, runs 5 ms, returns output
  std::string fs_path(const std::string& name) const { return dir_ + "/fs/" + name; }
  std::string eeprom_path() const { return dir_ + "/eeprom.bin"; }
  uint64_t worst_wait_us = 0;       // simulated time loop() spent waiting, worst call
  uint64_t worst_loop_wall_us = 0;  // host CPU time of the slowest loop() call (information)

 private:
  std::string dir_;
};

}  // namespace gluetest
