/* stm32f446re.ld: 512 KiB flash at 0x0800 0000 (the vector table first),
 * 128 KiB SRAM at 0x2000 0000 (SRAM1 112 KiB + SRAM2 16 KiB, contiguous).
 * No heap: nothing may call malloc (the link has no _sbrk, so it would fail).
 * The stack is the top of RAM; .stack reserves BOARD_STACK_SIZE below it so a
 * RAM that no longer leaves that much fails to link. */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 512K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}

_stack_size = 4K;
_estack = ORIGIN(RAM) + LENGTH(RAM);

SECTIONS
{
    .isr_vector : ALIGN(512)
    {
        KEEP(*(.isr_vector))
    } > FLASH

    .text :
    {
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx :
    {
        *(.ARM.exidx* .gnu.linkonce.armexidx.*)
    } > FLASH

    _sidata = LOADADDR(.data);
    .data : ALIGN(4)
    {
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) : ALIGN(4)
    {
        _sbss = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM

    .stack (NOLOAD) : ALIGN(8)
    {
        . = . + _stack_size;
    } > RAM

    /DISCARD/ :
    {
        *(.init) *(.fini) *(.init_array*) *(.fini_array*)
    }
}
ASSERT(_ebss + _stack_size <= _estack, "RAM: .data + .bss leave less than the stack")
