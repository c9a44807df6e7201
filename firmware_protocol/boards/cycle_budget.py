"""The worst-case cycle budget of one control period, counted from the disassembly.

Per SYNC the firmware receives SYNC (9 wire bytes on serial) and COMMAND (11),
runs driver_on_frame for each (the SYNC's SENSOR packed and queued), and its
interrupts send the 15-byte SENSOR (and, once in 100 periods, STATUS and POWER).
Each function's bound is its longest path (firmware_protocol.boards.disassembly)
with the loop trip bounds below, argued from the source. Two cycle figures:
`no wait` (every fetch hits the ART accelerator's cache or prefetch: Cortex-M4
execution cycles only) and `all miss` (every instruction waits the flash's 5
wait states at 180 MHz: ART and prefetch useless, the worst the memory can do).
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol.boards.build import BuildResult
from firmware_protocol.boards.disassembly import Bound, longest_path, parse

PERIOD_US = 1000.0                        # 1 kHz control
EXCEPTION_ENTRY_EXIT_CYCLES = 12 + 10     # Cortex-M4 stacking + unstacking, no FP context

# Trip bounds by nesting depth, from the code (see docs/firmware-board.md).
LOOP_BOUNDS: dict[str, tuple[int, ...]] = {
    "serial_rx_byte": (13, 13),           # COBS blocks and bytes <= 13 encoded; CRC <= 10 bytes x 8 bits
    "serial_encode_frame": (12, 8),       # raw <= 12 bytes (CRC over <= 10, x 8 bits), COBS <= 12
    "hal_send_frame": (15,),              # <= 15 wire bytes into the TX ring (serial); 8 data bytes (CAN)
    "link_receive": (32,),                # serial: RX_BYTES_PER_CALL; CAN: 8 data bytes
    "driver_on_frame": (10,),             # RESET_FAULT over the 10 fault bits
    "inputs_latch_faults": (5,),          # the board's 5 fault inputs
    "memcpy": (12,),                      # hot-path copies are <= 12 bytes
    "memset": (12,),
    "CAN1_RX0_IRQHandler": (3, 4),        # the FIFO holds 3 frames; 4 bytes per data word
    "CAN1_TX_IRQHandler": (3,),           # 3 mailboxes
}

PASS_FUNCTIONS = ("iwdg_kick", "encoders_poll", "inputs_poll", "inputs_latch_faults", "driver_poll")


@dataclass(frozen=True)
class Line:
    what: str
    count: int
    bound: Bound


@dataclass(frozen=True)
class Budget:
    link: str
    sysclk_hz: int
    wait_states: int
    per_sync: list[Line]
    pass_lines: list[Line]
    irq_latency_cycles: int
    irq_detail: str

    @staticmethod
    def total(lines: list[Line]) -> Bound:
        return Bound(sum(x.count * x.bound.instructions for x in lines),
                     sum(x.count * x.bound.cycles_no_wait for x in lines),
                     sum(x.count * x.bound.cycles_all_miss for x in lines))

    def us(self, cycles: int) -> float:
        return cycles * 1e6 / self.sysclk_hz

    def render(self) -> str:
        out = [f"cycle budget ({self.link}, {self.sysclk_hz // 1_000_000} MHz, flash {self.wait_states} wait states)",
               f"{'per SYNC':<46} {'n':>3} {'instr':>7} {'no wait':>8} {'all miss':>9}"]
        for line in self.per_sync:
            out.append(f"  {line.what:<44} {line.count:>3} {line.bound.instructions:>7} "
                       f"{line.bound.cycles_no_wait:>8} {line.bound.cycles_all_miss:>9}")
        work = self.total(self.per_sync)
        out.append(f"  {'total per SYNC (cycles)':<44} {'':>3} {work.instructions:>7} "
                   f"{work.cycles_no_wait:>8} {work.cycles_all_miss:>9}")
        out.append(f"  = {self.us(work.cycles_no_wait):.1f} us .. {self.us(work.cycles_all_miss):.1f} us "
                   f"of the {PERIOD_US:.0f} us period ({100 * self.us(work.cycles_all_miss) / PERIOD_US:.1f} % "
                   f"at worst)")
        one_pass = self.total(self.pass_lines)
        out.append(f"longest main-loop pass (one period's frames): {one_pass.instructions} instr, "
                   f"{self.us(one_pass.cycles_no_wait):.1f} .. {self.us(one_pass.cycles_all_miss):.1f} us")
        latency = self.us(one_pass.cycles_all_miss + self.per_sync_sync_cycles())
        out.append(f"SYNC received -> SENSOR queued: <= {latency:.1f} us (a whole pass in progress, then the SYNC)")
        out.append(f"interrupt latency: <= {self.irq_latency_cycles} cycles = {self.us(self.irq_latency_cycles):.2f} us "
                   f"({self.irq_detail})")
        return "\n".join(out)

    def per_sync_sync_cycles(self) -> int:
        return sum(x.count * x.bound.cycles_all_miss for x in self.per_sync if x.what.startswith("SYNC"))

    def worst_pass(self) -> Bound:
        return self.total(self.pass_lines)

    def worst_per_sync(self) -> Bound:
        return self.total(self.per_sync)


def analyse(result: BuildResult) -> Budget:
    """The budget of a built firmware (its link decides which receive path is counted)."""
    from firmware_protocol.boards.toolchain import find_toolchain

    tools = find_toolchain()
    text = tools.run(tools.objdump, "-d", "--no-show-raw-insn", str(result.elf))
    return budget_of(text, result.link, result.board.sysclk_hz, result.board.flash_wait_states)


def budget_of(objdump_text: str, link: str, sysclk_hz: int, wait_states: int) -> Budget:
    functions = parse(objdump_text)
    memo: dict[str, Bound] = {}

    def bound(name: str, **kw: object) -> Bound:
        if kw:
            return longest_path(functions, name, LOOP_BOUNDS, wait_states, None, **kw)  # type: ignore[arg-type]
        return longest_path(functions, name, LOOP_BOUNDS, wait_states, memo)

    on_frame = bound("driver_on_frame")
    per_sync: list[Line] = []
    if link == "serial":
        byte_plain = bound("serial_rx_byte", straight_only=True)
        byte_frame = bound("serial_rx_byte")
        receive_overhead = bound("link_receive", stub=frozenset({"serial_rx_byte"}))
        isr = bound("USART2_IRQHandler")
        isr = Bound(isr.instructions, isr.cycles_no_wait + EXCEPTION_ENTRY_EXIT_CYCLES,
                    isr.cycles_all_miss + EXCEPTION_ENTRY_EXIT_CYCLES)
        per_sync += [
            Line("SYNC: bytes that are no delimiter (7)", 7, byte_plain),
            Line("SYNC: delimiters (open, and close + decode)", 2, byte_frame),
            Line("SYNC: link_receive around them", 1, receive_overhead),
            Line("SYNC: driver_on_frame (SENSOR packed, framed)", 1, on_frame),
            Line("COMMAND: bytes that are no delimiter (9)", 9, byte_plain),
            Line("COMMAND: delimiters", 2, byte_frame),
            Line("COMMAND: link_receive around them", 1, receive_overhead),
            Line("COMMAND: driver_on_frame (force applied)", 1, on_frame),
            Line("TX interrupts: SENSOR 15 + STATUS 15 + POWER 11", 41, isr),
        ]
        isr_names = ("USART2_IRQHandler",)
    else:
        receive = bound("link_receive")
        rx_isr = bound("CAN1_RX0_IRQHandler")
        tx_isr = bound("CAN1_TX_IRQHandler")
        entry = EXCEPTION_ENTRY_EXIT_CYCLES
        per_sync += [
            Line("SYNC: RX0 interrupt", 1, Bound(rx_isr.instructions, rx_isr.cycles_no_wait + entry,
                                                 rx_isr.cycles_all_miss + entry)),
            Line("SYNC: link_receive", 1, receive),
            Line("SYNC: driver_on_frame (SENSOR packed, queued)", 1, on_frame),
            Line("COMMAND: RX0 interrupt", 1, Bound(rx_isr.instructions, rx_isr.cycles_no_wait + entry,
                                                    rx_isr.cycles_all_miss + entry)),
            Line("COMMAND: link_receive", 1, receive),
            Line("COMMAND: driver_on_frame (force applied)", 1, on_frame),
            Line("TX interrupts: SENSOR, STATUS, POWER", 3, Bound(tx_isr.instructions, tx_isr.cycles_no_wait + entry,
                                                               tx_isr.cycles_all_miss + entry)),
        ]
        isr_names = ("CAN1_RX0_IRQHandler", "CAN1_TX_IRQHandler")
    # a pass: its own calls, and at most one period's frames (the host sends one SYNC and
    # one COMMAND a period; a CONTROL or HELLO is rarer and is bounded by the same on_frame)
    pass_lines = [Line(name, 1, bound(name)) for name in PASS_FUNCTIONS]
    pass_lines += [Line("hal_now_us", 4, bound("hal_now_us"))]
    pass_lines += [x for x in per_sync if not x.what.startswith("TX")]
    longest_isr = max(bound(n).cycles_all_miss for n in isr_names) + EXCEPTION_ENTRY_EXIT_CYCLES
    masked = _masked_cycles(functions, wait_states)
    # entry: 12 cycles + the vector and first instructions from flash; then at worst one
    # same-priority handler ran first, or the longest masked section held it off
    latency = 12 + 2 * wait_states + max(longest_isr, masked)
    detail = (f"12 + vector fetch {2 * wait_states} + max(longest handler {longest_isr}, "
              f"longest masked section {masked})")
    return Budget(link=link, sysclk_hz=sysclk_hz, wait_states=wait_states, per_sync=per_sync,
                  pass_lines=pass_lines, irq_latency_cycles=latency, irq_detail=detail)


def _masked_cycles(functions: dict, wait_states: int) -> int:
    """The longest run of instructions between a cpsid i and the msr primask that ends it."""
    worst = 0
    for f in functions.values():
        run = None
        for insn in f.insns:
            if insn.mnemonic == "cpsid":
                run = 0
            elif run is not None:
                run += insn.exec_cycles() + wait_states
                if insn.mnemonic == "msr":
                    worst = max(worst, run)
                    run = None
    return worst
