# imucal board firmware: the portable C99 core, its host port (a shared
# library for Python + the C test runner) and the mps2-an386 image.
#
#   cmake -S firmware -B firmware/build && cmake --build firmware/build \
#     && ctest --test-dir firmware/build
cmake_minimum_required(VERSION 3.16)
project(imucal_firmware C)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()

option(IMUCAL_SANITIZE "build the host library and tests with -fsanitize=address,undefined" OFF)
option(IMUCAL_ARM "build the mps2-an386 image when arm-none-eabi-gcc is found" ON)

set(IMUCAL_CORE_SOURCES
  src/crc.c src/framing.c src/sha256.c src/hmac.c src/fmath.c
  src/nvm.c src/estimator.c src/field.c src/uds.c src/board.c src/board_dids.c src/board_mem.c
  src/board_stream.c src/board_field.c src/selftest.c
  src/isotp.c src/can.c src/uart_link.c src/hal_selftest.c src/ring.c)
# Warnings are errors; no FMA contraction: states must be bit-identical to
# the Python reference (firmware/README.md).
set(IMUCAL_WARN -Wall -Wextra -Wconversion -Wsign-conversion -Wshadow -Wstrict-prototypes
    -Wmissing-prototypes -Werror -ffp-contract=off)
set(IMUCAL_SAN_FLAGS)
if(IMUCAL_SANITIZE)
  set(IMUCAL_SAN_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
endif()

# The core, freestanding: no libc beyond memcpy/memset/memcmp/memmove.
add_library(imucal_core STATIC ${IMUCAL_CORE_SOURCES})
target_include_directories(imucal_core PUBLIC include)
target_compile_options(imucal_core PRIVATE ${IMUCAL_WARN} -ffreestanding ${IMUCAL_SAN_FLAGS})
set_target_properties(imucal_core PROPERTIES POSITION_INDEPENDENT_CODE ON)

# The host port as a shared library (ctypes: mocks/cfirmware.py).
add_library(imucal_host SHARED ports/host/host.c ${IMUCAL_CORE_SOURCES})
target_include_directories(imucal_host PUBLIC include ports/host)
target_compile_options(imucal_host PRIVATE ${IMUCAL_WARN} -fvisibility=default ${IMUCAL_SAN_FLAGS})
target_link_options(imucal_host PRIVATE ${IMUCAL_SAN_FLAGS})
set_target_properties(imucal_host PROPERTIES OUTPUT_NAME imucal_host)

# The C unit tests read the same vector files as the Python tests.
enable_testing()
get_filename_component(IMUCAL_VECTORS "${CMAKE_CURRENT_SOURCE_DIR}/../firmware_protocol/vectors" ABSOLUTE)
set(IMUCAL_TEST_SOURCES
  tests/runner.c tests/json.c tests/vectors.c tests/test_host.c
  tests/test_crc.c tests/test_framing.c tests/test_sha.c tests/test_nvm.c
  tests/test_estimator.c tests/test_uds.c tests/test_field.c
  tests/test_selftest.c tests/test_can.c tests/test_uart_link.c tests/test_hal_selftest.c
  tests/test_ring.c tests/test_f4_flash.c tests/f4_flash_sim.c
  ports/netduinoplus2/f4_flash.c
  ports/host/host.c ${IMUCAL_CORE_SOURCES})
function(imucal_test_runner name)
  add_executable(${name} ${IMUCAL_TEST_SOURCES})
  target_include_directories(${name} PRIVATE include ports/host tests ports/netduinoplus2)
  target_compile_options(${name} PRIVATE ${IMUCAL_WARN} ${ARGN})
  # the F4 flash driver against the simulated register block (tests/f4_flash_sim.c)
  target_compile_definitions(${name} PRIVATE F4_FLASH_SIM)
  target_link_options(${name} PRIVATE ${ARGN})
  add_test(NAME ${name} COMMAND ${name} ${IMUCAL_VECTORS})
endfunction()
imucal_test_runner(imucal_unit ${IMUCAL_SAN_FLAGS})
# The same tests under ASan + UBSan, always (a separate build of the sources).
imucal_test_runner(imucal_unit_sanitized
  -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -O1 -g)

# The Cortex-M4 image, cross-compiled in a build of its own.
if(IMUCAL_ARM)
  find_program(ARM_GCC arm-none-eabi-gcc)
  if(ARM_GCC)
    include(ExternalProject)
    # One cross build per port directory; extra arguments go to ExternalProject_Add.
    function(imucal_arm_port target dir)
      ExternalProject_Add(${target}
        SOURCE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/ports/${dir}
        BINARY_DIR ${CMAKE_CURRENT_BINARY_DIR}/${dir}
        CMAKE_ARGS
          -DCMAKE_TOOLCHAIN_FILE=${CMAKE_CURRENT_SOURCE_DIR}/cmake/arm-none-eabi.cmake
          -DIMUCAL_ROOT=${CMAKE_CURRENT_SOURCE_DIR}
          -DCMAKE_BUILD_TYPE=MinSizeRel
        BUILD_ALWAYS ON
        INSTALL_COMMAND ""
        ${ARGN})
    endfunction()
    imucal_arm_port(mps2_an386 mps2-an386)
    # The STM32F405 port (QEMU -M netduinoplus2, and the F4 flash driver's image).
    imucal_arm_port(netduinoplus2 netduinoplus2)
    # The C unit tests on the Cortex-M7 (double FPU) under semihosting, on demand.
    imucal_arm_port(mps2_an500 mps2-an500 EXCLUDE_FROM_ALL ON)
    message(STATUS "imucal: building the mps2-an386 and netduinoplus2 images with ${ARM_GCC}")
  else()
    message(STATUS "imucal: arm-none-eabi-gcc not found, the mps2-an386 image is NOT built "
                   "(apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)")
  endif()
endif()
