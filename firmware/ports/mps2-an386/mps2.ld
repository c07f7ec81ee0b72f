/* mps2-an386 (QEMU): code in ZBT SSRAM1 at 0, data in SSRAM2/3 at 0x20000000.
 * The emulated flash (NVM) and the retained RAM sit in regions no section
 * is placed in, so neither QEMU's loader (which restores the ELF's
 * segments on SYSRESETREQ) nor the startup code touches them: they survive
 * the firmware's own reset, and start as zeros at power-on. */
MEMORY
{
  CODE (rx)    : ORIGIN = 0x00000000, LENGTH = 4M
  RAM (rwx)    : ORIGIN = 0x20000000, LENGTH = 0x00300000
  NVM (rw)     : ORIGIN = 0x20300000, LENGTH = 0x00010000
  RETAIN (rw)  : ORIGIN = 0x20310000, LENGTH = 0x00001000
  PROV (r)     : ORIGIN = 0x203F0000, LENGTH = 0x00001000
}

__nvm_start = ORIGIN(NVM);
__nvm_size = LENGTH(NVM);
__retained_start = ORIGIN(RETAIN);
__prov_start = ORIGIN(PROV);
__stack_top = ORIGIN(RAM) + LENGTH(RAM);

ENTRY(Reset_Handler)

SECTIONS
{
  .text : {
    KEEP(*(.vectors))
    *(.text*)
    *(.rodata*)
    . = ALIGN(4);
  } > CODE
  .ARM.exidx : { *(.ARM.exidx*) } > CODE
  __data_load = LOADADDR(.data);
  .data : {
    __data_start = .;
    *(.data*)
    . = ALIGN(4);
    __data_end = .;
  } > RAM AT > CODE
  .bss (NOLOAD) : {
    __bss_start = .;
    *(.bss*)
    *(COMMON)
    . = ALIGN(4);
    __bss_end = .;
  } > RAM
}
