// The broker, subscriber and board of glue_harness.h.
#include "glue_harness.h"

#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdlib.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <fstream>
#include <thread>

#include "board.h"
#include "config.h"
#include "hostsim.h"

namespace gluetest {

namespace {

uint16_t free_port() {
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a = {};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof(a));
  socklen_t len = sizeof(a);
  getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  close(fd);
  return ntohs(a.sin_port);
}

bool port_open(uint16_t port) {
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a = {};
  a.sin_family = AF_INET;
  a.sin_port = htons(port);
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  bool ok = connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof(a)) == 0;
  close(fd);
  return ok;
}

std::string make_temp_dir() {
  char tmpl[] = "/tmp/arcscan-glue-XXXXXX";
  const char* d = mkdtemp(tmpl);
  return d ? d : "";
}

struct MosqLib {
  MosqLib() { mosquitto_lib_init(); }
} g_lib;

}  // namespace

Broker::Broker() {
  dir_ = make_temp_dir();
  port_ = free_port();
  std::string conf = dir_ + "/mosquitto.conf";
  std::ofstream(conf) << "listener " << port_ << " 127.0.0.1\nallow_anonymous true\n";
  pid_ = fork();
  if (pid_ == 0) {
    execlp("mosquitto", "mosquitto", "-c", conf.c_str(), static_cast<char*>(nullptr));
    _exit(127);
  }
  for (int i = 0; i < 200 && !port_open(port_); ++i) usleep(20000);
  EXPECT_TRUE(port_open(port_)) << "mosquitto did not start on port " << port_;
}

Broker::~Broker() {
  if (pid_ > 0) {
    kill(pid_, SIGTERM);
    waitpid(pid_, nullptr, 0);
  }
  std::string cmd = "rm -rf '" + dir_ + "'";
  if (system(cmd.c_str()) != 0) fprintf(stderr, "cannot remove %s\n", dir_.c_str());
}

Subscriber::Subscriber(uint16_t port, const std::string& topic) {
  m_ = mosquitto_new(nullptr, true, this);
  mosquitto_message_callback_set(m_, on_message);
  mosquitto_subscribe_callback_set(m_, [](mosquitto*, void* self, int, int, const int*) {
    static_cast<Subscriber*>(self)->subscribed_ = true;
  });
  EXPECT_EQ(mosquitto_connect(m_, "127.0.0.1", port, 30), MOSQ_ERR_SUCCESS);
  mosquitto_subscribe(m_, nullptr, topic.c_str(), 1);
  mosquitto_loop_start(m_);
  for (int i = 0; i < 200 && !subscribed_; ++i) usleep(10000);
  EXPECT_TRUE(subscribed_) << "subscription to " << topic << " not acknowledged";
}

Subscriber::~Subscriber() {
  mosquitto_disconnect(m_);
  mosquitto_loop_stop(m_, true);
  mosquitto_destroy(m_);
}

void Subscriber::on_message(mosquitto*, void* self, const mosquitto_message* msg) {
  auto* s = static_cast<Subscriber*>(self);
  std::lock_guard<std::mutex> lock(s->mu_);
  s->got_.push_back({msg->topic, std::string(static_cast<const char*>(msg->payload),
                                             static_cast<size_t>(msg->payloadlen)),
                     msg->retain});
}

void Subscriber::publish(const std::string& topic, const std::string& payload) {
  mosquitto_publish(m_, nullptr, topic.c_str(), static_cast<int>(payload.size()), payload.data(),
                    1, false);
}

std::vector<Received> Subscriber::messages() {
  std::lock_guard<std::mutex> lock(mu_);
  return got_;
}

size_t Subscriber::count(const std::string& suffix, const std::string& part) {
  std::lock_guard<std::mutex> lock(mu_);
  size_t n = 0;
  for (auto& r : got_) {
    bool t = r.topic.size() >= suffix.size() &&
             r.topic.compare(r.topic.size() - suffix.size(), suffix.size(), suffix) == 0;
    if (t && r.payload.find(part) != std::string::npos) ++n;
  }
  return n;
}

std::string Subscriber::last(const std::string& suffix) {
  std::lock_guard<std::mutex> lock(mu_);
  for (auto it = got_.rbegin(); it != got_.rend(); ++it) {
    if (it->topic.size() >= suffix.size() &&
        it->topic.compare(it->topic.size() - suffix.size(), suffix.size(), suffix) == 0) {
      return it->payload;
    }
  }
  return "";
}

void Subscriber::clear() {
  std::lock_guard<std::mutex> lock(mu_);
  got_.clear();
}

Board::Board(uint16_t broker_port, uint32_t assoc_ms) {
  dir_ = make_temp_dir();
  std::string fs = dir_ + "/fs";
  EXPECT_EQ(mkdir(fs.c_str(), 0755), 0);
  std::ofstream(fs + "/settings.json")
      << "{\"wifi_ssid\":\"lab\",\"wifi_pass\":\"secret\",\"broker_host\":\"broker.lan\","
         "\"broker_port\":1883,\"rig_id\":\"g1\"}";
  hostsim::fs_set_root(fs.c_str());
  hostsim::eeprom_set_path(eeprom_path().c_str());
  if (broker_port) hostsim::net_set_broker("127.0.0.1", broker_port);
  hostsim::net_set_assoc_ms(assoc_ms);
  hostsim::mech_arc({board::kPinStep, board::kPinDir, board::kPinEndstop,
                     board::kEndstopPressedLevel ? HIGH : LOW,
                     rigcore::steps_per_deg(rigcore::config_defaults()), -98.0f, 0.0f});
  hostsim::set_input(board::kPinEstop, board::kEstopPressedLevel ? LOW : HIGH);
}

Board::~Board() {
  std::string cmd = "rm -rf '" + dir_ + "'";
  if (system(cmd.c_str()) != 0) fprintf(stderr, "cannot remove %s\n", dir_.c_str());
}

void Board::boot() { setup(); }

uint64_t Board::step() {
  hostsim::advance_ms(1);
  uint64_t before = hostsim::waited_us();
  auto t0 = std::chrono::steady_clock::now();
  loop();
  auto wall = std::chrono::duration_cast<std::chrono::microseconds>(
                  std::chrono::steady_clock::now() - t0).count();
  uint64_t waited = hostsim::waited_us() - before;
  if (waited > worst_wait_us) worst_wait_us = waited;
  if (static_cast<uint64_t>(wall) > worst_loop_wall_us) worst_loop_wall_us = static_cast<uint64_t>(wall);
  return waited;
}

bool Board::run_until(const std::function<bool()>& pred, uint32_t max_ms) {
  for (uint32_t i = 0; i < max_ms; ++i) {
    if (pred()) return true;
    step();
    if (i % 4 == 0) std::this_thread::sleep_for(std::chrono::microseconds(100));
  }
  // The broker and the subscriber run on the wall clock, on a shared machine: give what is
  // already on its way a little wall time to arrive before calling it missing.
  auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(3);
  while (!pred() && std::chrono::steady_clock::now() < deadline) {
    step();
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  return pred();
}

void Board::run(uint32_t ms) {
  for (uint32_t i = 0; i < ms; ++i) {
    step();
    if (i % 4 == 0) std::this_thread::sleep_for(std::chrono::microseconds(100));
  }
}

std::string Board::console(const std::string& line) {
  hostsim::serial_take();
  hostsim::serial_feed(line + "\n");
  run(5);
  return hostsim::serial_take();
}

}  // namespace gluetest
