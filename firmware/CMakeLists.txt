# Native build of the rig firmware core (rigcore), the protocol simulator (rig-sim) and the
# firmware tests (GoogleTest, registered with ctest). The ESP8266 build is PlatformIO's job.
cmake_minimum_required(VERSION 3.16)
project(arcscan_firmware CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

set(ARCSCAN_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/..)
set(RIGCORE_WARNINGS -Wall -Wextra -Wshadow -Wconversion -Wno-sign-conversion -Werror)

# rigcore compiles as it does for the device: no exceptions, no RTTI.
add_library(rigcore STATIC
  lib/rigcore/errors.cpp
  lib/rigcore/text.cpp
  lib/rigcore/json.cpp
  lib/rigcore/config.cpp
  lib/rigcore/codec.cpp
  lib/rigcore/dispatch.cpp
  lib/rigcore/rig.cpp
  lib/rigcore/motion.cpp
  lib/rigcore/stepgen.cpp)
target_include_directories(rigcore PUBLIC lib/rigcore)
target_compile_options(rigcore PRIVATE ${RIGCORE_WARNINGS} -fno-exceptions -fno-rtti)

add_library(rigsim_model STATIC sim/sim_model.cpp)
target_include_directories(rigsim_model PUBLIC sim)
target_link_libraries(rigsim_model PUBLIC rigcore)
target_compile_options(rigsim_model PRIVATE ${RIGCORE_WARNINGS})

find_library(MOSQUITTO_LIB mosquitto REQUIRED)
find_path(MOSQUITTO_INCLUDE mosquitto.h REQUIRED)
add_executable(rig-sim sim/main.cpp sim/transport.cpp)
set_target_properties(rig-sim PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/sim)
target_include_directories(rig-sim PRIVATE ${MOSQUITTO_INCLUDE})
target_link_libraries(rig-sim PRIVATE rigsim_model ${MOSQUITTO_LIB})
target_compile_options(rig-sim PRIVATE -Wall -Wextra -Werror)

# The codec alone, over stdin, so the Python codec can be checked against it.
add_executable(rigcore-decode tools/decode.cpp)
set_target_properties(rigcore-decode PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/tools)
target_link_libraries(rigcore-decode PRIVATE rigcore)
target_compile_options(rigcore-decode PRIVATE ${RIGCORE_WARNINGS})

# The ESP8266 glue (src/) itself, compiled for Linux against stand-ins of the Arduino core,
# ESP8266WiFi, PubSubClient, Servo, LittleFS, EEPROM and ArduinoOTA (host/include), with a
# simulated clock that drives the step timer and a socket that can stall and drop.
add_library(firmware_host_edge STATIC
  host/src/arduino.cpp
  host/src/net.cpp
  host/src/pubsub.cpp
  host/src/storage.cpp
  host/src/devices.cpp)
target_include_directories(firmware_host_edge PUBLIC host/include PRIVATE host/src)
target_compile_options(firmware_host_edge PRIVATE -Wall -Wextra -Werror)
add_library(firmware_glue_host STATIC src/main.cpp src/settings.cpp src/console.cpp)
target_include_directories(firmware_glue_host PUBLIC src)
target_link_libraries(firmware_glue_host PUBLIC rigcore firmware_host_edge)
target_compile_options(firmware_glue_host PRIVATE -Wall -Wextra -Werror)
add_executable(rig-host host/src/rig_host.cpp)
set_target_properties(rig-host PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})
target_link_libraries(rig-host PRIVATE firmware_glue_host)
target_compile_options(rig-host PRIVATE -Wall -Wextra -Werror)

# --- tests -----------------------------------------------------------------------------------
option(ARCSCAN_FIRMWARE_TESTS "Build the GoogleTest suite" ON)
if(ARCSCAN_FIRMWARE_TESTS)
  enable_testing()
  find_package(GTest QUIET)
  if(NOT GTest_FOUND)
    # Debian's libgtest-dev ships the sources; build them here.
    add_subdirectory(/usr/src/googletest ${CMAKE_BINARY_DIR}/googletest EXCLUDE_FROM_ALL)
    add_library(GTest::gtest ALIAS gtest)
    add_library(GTest::gtest_main ALIAS gtest_main)
  endif()
  include(GoogleTest)
  file(GLOB FIRMWARE_TEST_SOURCES CONFIGURE_DEPENDS ${ARCSCAN_ROOT}/tests/firmware/*.cpp)
  add_executable(firmware_tests ${FIRMWARE_TEST_SOURCES})
  target_include_directories(firmware_tests PRIVATE ${ARCSCAN_ROOT}/tests/firmware)
  target_link_libraries(firmware_tests PRIVATE rigsim_model GTest::gtest GTest::gtest_main)
  target_compile_definitions(firmware_tests PRIVATE
    ARCSCAN_VECTORS_DIR="${ARCSCAN_ROOT}/protocol/vectors")
  gtest_discover_tests(firmware_tests DISCOVERY_TIMEOUT 30)

  # The glue in the host build, against a real mosquitto: one board per process, which is
  # what gtest_discover_tests gives (each test is its own ctest run).
  file(GLOB GLUE_TEST_SOURCES CONFIGURE_DEPENDS ${ARCSCAN_ROOT}/tests/firmware/host/*.cpp)
  add_executable(firmware_glue_tests ${GLUE_TEST_SOURCES})
  target_include_directories(firmware_glue_tests PRIVATE ${ARCSCAN_ROOT}/tests/firmware/host
                             ${MOSQUITTO_INCLUDE})
  target_link_libraries(firmware_glue_tests PRIVATE firmware_glue_host ${MOSQUITTO_LIB}
                        GTest::gtest GTest::gtest_main)
  gtest_discover_tests(firmware_glue_tests DISCOVERY_TIMEOUT 30 PROPERTIES TIMEOUT 120)

  # "No heap after start": rigcore must not even reference an allocator, nor stdio.
  add_test(NAME Rigcore.ReferencesNoAllocatorAndNoStdio
           COMMAND sh -c "nm -u -C $<TARGET_FILE:rigcore> | grep -E 'malloc|calloc|realloc|free$|operator new|operator delete|printf|puts|fopen' && exit 1 || exit 0")

  # rig-sim's command line: a bad config file is refused with the key named, before any
  # network use (the broker port is unreachable on purpose).
  add_test(NAME RigSim.RefusesABadConfigFileNamingTheKey
           COMMAND rig-sim --broker 127.0.0.1:9 --rig-id t --config
                   ${ARCSCAN_ROOT}/tests/firmware/data/bad_config.json)
  set_tests_properties(RigSim.RefusesABadConfigFileNamingTheKey PROPERTIES
                       PASS_REGULAR_EXPRESSION "settle_time 20 outside \\[0, 10\\]" TIMEOUT 10)
  add_test(NAME RigSim.RefusesAnUnknownFault
           COMMAND rig-sim --broker 127.0.0.1:9 --rig-id t --fault warp-drive)
  set_tests_properties(RigSim.RefusesAnUnknownFault PROPERTIES
                       PASS_REGULAR_EXPRESSION "unknown fault 'warp-drive'" TIMEOUT 10)
endif()
