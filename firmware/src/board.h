// Every pin and board constant of the rig in one place (Wemos D1 mini / NodeMCU v2 labels).
// Logic never lives here; change a pin here and nowhere else.
#pragma once

#include <Arduino.h>

namespace board {

// Stepper driver (A4988 / DRV8825 / TMC2208 in step-dir mode) for the arc's Nema 17. Steps
// come from rigcore::StepGen in the timer interrupt: a pulse is one 50 us tick high (DRV8825
// needs 1.9 us, A4988 1 us), DIR changes at least a tick before the next rising edge.
constexpr uint8_t kPinStep = D1;
constexpr uint8_t kPinDir = D2;
// Driver enable, active low. Wire it through the e-stop's first NC contact with a 10k pull-up
// to 3.3 V at the driver: pressing the e-stop (or a broken wire) lets the pull-up disable the
// driver in hardware, whatever the firmware does.
constexpr uint8_t kPinEnable = D3;
constexpr uint32_t kDriverMinPulseUs = 2;  // DRV8825: 1.9 us, the slowest listed driver
constexpr int kPinStall = -1;              // driver DIAG output, if wired (TMC2209); -1: none
// Arc endstop: a normally-closed switch to GND with the input pulled up, so a broken wire
// reads as "pressed" and homing fails safe instead of driving into the frame.
constexpr uint8_t kPinEndstop = D5;
constexpr bool kEndstopPressedLevel = HIGH;
// Hardware e-stop, second NC contact to GND, input pulled up: pressed or unplugged reads HIGH
// and latches the e-stop in the firmware too (reported, and `reset` refused while it is open).
constexpr uint8_t kPinEstop = D7;
constexpr bool kEstopPressedLevel = HIGH;
// Turntable MG90s servo signal.
constexpr uint8_t kPinServo = D6;

constexpr uint32_t kSerialBaud = 115200;
// PubSubClient's packet buffer: the largest message (get_config ack, ~560 bytes with topic)
// plus headroom.
constexpr uint16_t kMqttBuffer = 1024;
constexpr uint16_t kMqttKeepaliveS = 10;
// Socket waits. A write never waits (the link writes only what the send buffer takes whole,
// with the socket's timeout at 0 once connected), so these bound only connect(): DNS and the
// TCP handshake, then the broker's CONNACK, both tried only while no axis moves. PubSubClient
// counts its timeout in whole seconds.
constexpr uint32_t kTcpTimeoutMs = 250;
constexpr uint16_t kMqttSocketTimeoutS = 1;
constexpr uint32_t kBackoffFirstMs = 1000;
constexpr uint32_t kBackoffMaxMs = 30000;
// How long one WiFi.begin() may associate before it counts as failed (a new begin() restarts
// the association, so it is never called while one is under way).
constexpr uint32_t kWifiAssocTimeoutMs = 20000;
constexpr uint32_t kRssiPeriodMs = 2000;

}  // namespace board
