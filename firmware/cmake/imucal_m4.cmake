# The Cortex-M4 builds the ARM ports share (mps2-an386, netduinoplus2): the
# core's sources, -Os, the project's warnings. Include with IMUCAL_ROOT set;
# set IMUCAL_LDSCRIPT before calling imucal_m4_image.
set(CORE_MODULES crc framing sha256 hmac fmath nvm estimator field uds
    board board_dids board_mem board_stream board_field selftest isotp can uart_link hal_selftest ring)
set(CORE_SOURCES)
foreach(m ${CORE_MODULES})
  list(APPEND CORE_SOURCES ${IMUCAL_ROOT}/src/${m}.c)
endforeach()

set(M4 -mcpu=cortex-m4 -mthumb -mfloat-abi=soft)
set(M4F -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16)
set(WARN -Wall -Wextra -Wconversion -Wsign-conversion -Wshadow -Werror -ffp-contract=off)
# -fstack-usage -fcallgraph-info=su: a .su and a .ci file per object, for
# firmware/tools/stack.py (the worst-case stack); they do not change the code.
set(OPT -Os -ffunction-sections -fdata-sections -ffreestanding -g -fstack-usage
    -fcallgraph-info=su)

function(imucal_m4_lib name cpu)
  add_library(${name} STATIC ${CORE_SOURCES})
  target_include_directories(${name} PUBLIC ${IMUCAL_ROOT}/include)
  target_compile_options(${name} PRIVATE ${cpu} ${WARN} ${OPT})
endfunction()

function(imucal_m4_image name lib cpu)
  add_executable(${name} ${ARGN})
  set_target_properties(${name} PROPERTIES SUFFIX ".elf")
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR} ${IMUCAL_ROOT}/include
    ${IMUCAL_ROOT}/ports/qemu-board)
  target_compile_options(${name} PRIVATE ${cpu} ${WARN} ${OPT})
  target_link_libraries(${name} PRIVATE ${lib})
  target_link_options(${name} PRIVATE ${cpu} -nostartfiles -T ${IMUCAL_LDSCRIPT}
    -Wl,--gc-sections -Wl,-Map=${CMAKE_CURRENT_BINARY_DIR}/${name}.map --specs=nano.specs
    --specs=nosys.specs)
endfunction()

