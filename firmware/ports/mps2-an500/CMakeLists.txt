# The C unit tests on mps2-an500 (QEMU, Cortex-M7 with the double-precision
# FPU), built as a project's IDE would build the core: gnu99, no
# -ffp-contract flag (GCC's default there is "fast"), so only the core's own
# pragma (src/fp_contract_off.h) keeps a * b + c unfused. Two images:
#   imucal_unit_m7           the vector files must pass bit for bit
#   imucal_unit_m7_contract  the pragma disabled (IMUCAL_ALLOW_FP_CONTRACT):
#                            the numerics self-test must catch it
# Run: qemu-system-arm -M mps2-an500 -nographic -monitor none -serial none
#   -semihosting-config enable=on,target=native,arg=unit,arg=<vectors dir>
#   -kernel imucal_unit_m7.elf      (tests/firmware/test_qemu_an500.py)
cmake_minimum_required(VERSION 3.16)
project(imucal_mps2_an500 C)

if(NOT IMUCAL_ROOT)
  get_filename_component(IMUCAL_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." ABSOLUTE)
endif()
set(CMAKE_C_STANDARD 99)
set(CMAKE_C_EXTENSIONS ON)
set(MODULES crc framing sha256 hmac fmath nvm estimator field uds
    board board_dids board_mem board_stream board_field selftest isotp can uart_link hal_selftest ring)
set(SOURCES)
foreach(m ${MODULES})
  list(APPEND SOURCES ${IMUCAL_ROOT}/src/${m}.c)
endforeach()
foreach(t runner json vectors test_host test_crc test_framing test_sha test_nvm test_estimator test_uds
          test_field test_selftest test_can test_uart_link test_hal_selftest
          test_ring)
  list(APPEND SOURCES ${IMUCAL_ROOT}/tests/${t}.c)
endforeach()
list(APPEND SOURCES ${IMUCAL_ROOT}/ports/host/host.c ${CMAKE_CURRENT_SOURCE_DIR}/startup.c)

set(M7 -mcpu=cortex-m7 -mthumb -mfpu=fpv5-d16 -mfloat-abi=hard)
function(imucal_m7_unit name)
  add_executable(${name} ${SOURCES})
  set_target_properties(${name} PROPERTIES SUFFIX ".elf")
  target_include_directories(${name} PRIVATE ${IMUCAL_ROOT}/include ${IMUCAL_ROOT}/ports/host
                             ${IMUCAL_ROOT}/tests)
  target_compile_options(${name} PRIVATE ${M7} -Os -g ${ARGN})
  target_link_options(${name} PRIVATE ${M7} -T ${CMAKE_CURRENT_SOURCE_DIR}/an500.ld
    --specs=rdimon.specs -Wl,--gc-sections)
endfunction()
imucal_m7_unit(imucal_unit_m7)
imucal_m7_unit(imucal_unit_m7_contract -DIMUCAL_ALLOW_FP_CONTRACT -ffp-contract=fast)
