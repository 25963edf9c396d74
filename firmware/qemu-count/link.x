/* qemu virt: RAM at 0x80000000; the program, its data and a 64 KiB stack. */
MEMORY { RAM : ORIGIN = 0x80000000, LENGTH = 16M }
ENTRY(_start)
SECTIONS {
  .text : { KEEP(*(.text.start)) *(.text .text.*) } > RAM
  .rodata : { *(.rodata .rodata.*) *(.srodata .srodata.*) } > RAM
  .data : { *(.data .data.*) *(.sdata .sdata.*) } > RAM
  .bss (NOLOAD) : { _sbss = .; *(.bss .bss.*) *(.sbss .sbss.*) *(COMMON) _ebss = .; } > RAM
  . = ALIGN(16);
  . = . + 65536;
  _stack_top = .;
  /DISCARD/ : { *(.eh_frame) *(.eh_frame_hdr) }
}
