"""Functions of a linked Thumb-2 image, from arm-none-eabi-objdump -d: instructions,
basic blocks, calls and loops, and each function's longest path in instructions
and in worst-case cycles.

The longest path: blocks in address order, backward branches are loops (each
block inside one is weighted by the loop's trip bound, nested loops multiply),
forward edges form a DAG whose heaviest entry-to-exit path is the bound. A
call adds the callee's bound at its call site; a branch to another function
(a tail call) does the same and ends the path. Bounds are upper bounds as long
as every loop's trip count is within the bound given for its function.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

FUNC_RE = re.compile(r"^([0-9a-f]+) <([^>]+)>:$")
INSN_RE = re.compile(r"^\s+([0-9a-f]+):\t(\S+)\s*(.*)$")   # objdump -d --no-show-raw-insn
TARGET_RE = re.compile(r"\b([0-9a-f]+) <([^>+]+)(\+0x[0-9a-f]+)?>")
BRANCH_RE = re.compile(r"^(b|b\.n|b\.w|b(eq|ne|cs|cc|hs|lo|mi|pl|vs|vc|hi|ls|ge|lt|gt|le)(\.n|\.w)?|cbz|cbnz)$")
CALLS = ("bl", "blx")
CONDITIONAL_RE = re.compile(r"^(b(eq|ne|cs|cc|hs|lo|mi|pl|vs|vc|hi|ls|ge|lt|gt|le)(\.n|\.w)?|cbz|cbnz)$")


@dataclass(frozen=True)
class Insn:
    addr: int
    mnemonic: str
    operands: str

    @property
    def target(self) -> tuple[int, str, bool] | None:
        """A direct branch's (address, symbol, lands-on-the-symbol) if it names one."""
        m = TARGET_RE.search(self.operands)
        return (int(m.group(1), 16), m.group(2), m.group(3) is None) if m else None

    def exec_cycles(self) -> int:
        """Cortex-M4 execution cycles, upper bound, fetch excluded (ARM DDI 0439 timings)."""
        m = self.mnemonic.split(".")[0]
        if m in ("push", "pop", "ldm", "ldmia", "stm", "stmia", "stmdb", "vpush", "vpop"):
            regs = self.operands.count(",") + 1
            return 1 + regs + (3 if "pc" in self.operands else 0)
        if m in ("udiv", "sdiv"):
            return 12
        if m.startswith(("ldr", "str", "ldrex", "strex")):
            return 2
        if self.mnemonic in CALLS or BRANCH_RE.match(self.mnemonic) or m == "bx":
            return 1 + 3                  # pipeline refill on a taken branch
        return 1

    def is_return(self) -> bool:
        m = self.mnemonic.split(".")[0]
        pops_pc = m in ("pop", "ldm", "ldmia", "ldmfd") and "pc" in self.operands.split("{")[-1]
        return (m == "bx" and self.operands.startswith("lr")) or pops_pc \
            or (m.startswith("ldr") and self.operands.startswith("pc"))

    def is_indirect(self) -> bool:
        m = self.mnemonic.split(".")[0]
        return m in ("blx", "tbb", "tbh") or (m == "bx" and not self.operands.startswith("lr")) \
            or (m == "mov" and self.operands.startswith("pc"))


@dataclass
class Function:
    name: str
    addr: int
    insns: list[Insn] = field(default_factory=list)

    def calls(self) -> list[str]:
        out = []
        for insn in self.insns:
            t = insn.target
            if t and (insn.mnemonic in CALLS or (BRANCH_RE.match(insn.mnemonic) and t[1] != self.name)):
                out.append(t[1])
        return out

    def successors(self, i: int) -> list[int]:
        """Indices of the instructions that can follow instruction i inside this function."""
        insn = self.insns[i]
        out = []
        t = insn.target
        is_branch = bool(BRANCH_RE.match(insn.mnemonic))
        if is_branch and t is not None and t[1] == self.name:
            j = self.index_of(t[0])
            if j is not None:
                out.append(j)
        unconditional = is_branch and not CONDITIONAL_RE.match(insn.mnemonic)
        if not insn.is_return() and not unconditional and i + 1 < len(self.insns):
            out.append(i + 1)
        return out

    def index_of(self, addr: int) -> int | None:
        if not hasattr(self, "_index"):
            self._index = {insn.addr: k for k, insn in enumerate(self.insns)}
        return self._index.get(addr)

    def loops(self) -> list[frozenset[int]]:
        """Every natural loop as the set of its instruction indices, one per header.

        Back edges are found by a depth-first search of the control flow (an
        edge to an instruction on the search's stack); a loop is its header and
        everything that reaches the back edge without passing the header. (gcc
        also branches backward to a shared epilogue; that is no back edge.)"""
        n = len(self.insns)
        if n == 0:
            return []
        back: list[tuple[int, int]] = []
        state = [0] * n                   # 0 new, 1 on the stack, 2 done
        stack = [(0, iter(self.successors(0)))]
        state[0] = 1
        while stack:
            u, it = stack[-1]
            v = next(it, None)
            if v is None:
                state[u] = 2
                stack.pop()
            elif state[v] == 1:
                back.append((u, v))
            elif state[v] == 0:
                state[v] = 1
                stack.append((v, iter(self.successors(v))))
        preds: list[list[int]] = [[] for _ in range(n)]
        for u in range(n):
            for v in self.successors(u):
                preds[v].append(u)
        by_header: dict[int, set[int]] = {}
        for tail, head in back:
            body = by_header.setdefault(head, {head})
            todo = [tail]
            while todo:
                k = todo.pop()
                if k not in body:
                    body.add(k)
                    todo.extend(preds[k])
        return [frozenset(body) for _, body in sorted(by_header.items())]


def parse(objdump_text: str) -> dict[str, Function]:
    """objdump -d output -> functions by name (literal pools and padding dropped)."""
    functions: dict[str, Function] = {}
    current: Function | None = None
    for line in objdump_text.splitlines():
        m = FUNC_RE.match(line)
        if m:
            current = Function(name=m.group(2), addr=int(m.group(1), 16))
            functions[current.name] = current
            continue
        m = INSN_RE.match(line)
        if m and current is not None:
            mnemonic, operands = m.group(2), m.group(3).split("@")[0].strip()
            if mnemonic.startswith("."):
                continue                  # a literal pool word or padding
            current.insns.append(Insn(int(m.group(1), 16), mnemonic, operands))
    return functions


class UnboundedLoop(ValueError):
    """A loop in a function the budget has no trip bound for."""


@dataclass(frozen=True)
class Bound:
    instructions: int
    cycles_no_wait: int                   # every fetch hits (ART cache or prefetch)
    cycles_all_miss: int                  # every instruction's fetch waits the flash's wait states


def longest_path(functions: dict[str, Function], name: str, loop_bounds: dict[str, tuple[int, ...]],
                 wait_states: int, _memo: dict[str, Bound] | None = None,
                 stub: frozenset[str] = frozenset(), straight_only: bool = False) -> Bound:
    """The bound of one call of `name`, callees included (those in `stub` count 0).

    loop_bounds[name] gives the trip bound of its loops by nesting depth: an
    instruction inside loops at depths 1..k is weighted by the product of the
    first k bounds (the last bound repeats for deeper loops).
    straight_only: the heaviest path that runs no loop and calls nothing (a
    bound for an input known to take such a path, e.g. a byte that is not a
    frame's delimiter); the memo is not used for it.

    Every loop region (overlapping loops merged) is one node whose weight is
    the sum of all its instructions, each times trips^(loops around it): every
    branch of the body taken on every iteration, a bound however the body's
    paths go. The rest is the heaviest forward path between those nodes.
    """
    memo = {} if _memo is None or straight_only else _memo
    if name in stub:
        return Bound(0, 0, 0)
    if name in memo:
        return memo[name]
    f = functions[name]
    loops = f.loops()
    if loops and name not in loop_bounds:
        raise UnboundedLoop(f"{name} has {len(loops)} loop(s) and no trip bound")
    trips = loop_bounds.get(name, (1,))
    insns = f.insns

    def weight(i: int) -> Bound:
        insn = insns[i]
        depth = sum(1 for body in loops if i in body)
        mult = 1
        for level in range(depth):
            mult *= trips[min(level, len(trips) - 1)]
        own = Bound(1, insn.exec_cycles(), insn.exec_cycles() + wait_states)
        if insn.is_indirect():
            raise ValueError(f"{name}: indirect branch at {insn.addr:#x} ({insn.mnemonic} {insn.operands})")
        callee = _callee(insn, name)
        if callee is not None:
            own = _add(own, longest_path(functions, callee, loop_bounds, wait_states, memo, stub))
        return Bound(own.instructions * mult, own.cycles_no_wait * mult, own.cycles_all_miss * mult)

    # nodes: loop regions (loops sharing an instruction merged), and every instruction outside them
    regions: list[set[int]] = []
    for body in loops:
        merged = set(body)
        for r in [r for r in regions if r & merged]:
            merged |= r
            regions.remove(r)
        regions.append(merged)
    node_of: list[int] = [-1] * len(insns)
    node_first: list[int] = []
    for r in regions:
        first = min(r)
        node_first.append(first)
        for i in r:
            node_of[i] = len(node_first) - 1
    for i in range(len(insns)):
        if node_of[i] < 0:
            node_first.append(i)
            node_of[i] = len(node_first) - 1
    n_nodes = len(node_first)
    node_weight = [Bound(0, 0, 0)] * n_nodes
    for i in range(len(insns)):
        node_weight[node_of[i]] = _add(node_weight[node_of[i]], weight(i))
    succ: list[set[int]] = [set() for _ in range(n_nodes)]
    exits = [False] * n_nodes
    for i, insn in enumerate(insns):
        u = node_of[i]
        t = insn.target
        if insn.is_return() or (BRANCH_RE.match(insn.mnemonic) and t is not None and t[1] != name):
            exits[u] = True
        for j in f.successors(i):
            if node_of[j] != u:
                succ[u].add(node_of[j])
    order = _topological(succ)
    if order is None:
        raise UnboundedLoop(f"{name}: a cycle the loop finder did not see")
    barred = [False] * n_nodes
    if straight_only:
        for i, insn in enumerate(insns):
            if _callee(insn, name) is not None and not insn.is_return() and insn.mnemonic in CALLS:
                barred[node_of[i]] = True
        for r in regions:
            for i in r:
                barred[node_of[i]] = True
    best: list[Bound | None] = [None] * n_nodes
    entry = node_of[0]
    best[entry] = None if barred[entry] else node_weight[entry]
    result: Bound | None = None
    for u in order:
        here = best[u]
        if here is None or barred[u]:
            continue
        if exits[u] and (result is None or here.cycles_all_miss > result.cycles_all_miss):
            result = here
        for v in succ[u]:
            if barred[v]:
                continue
            cand = _add(here, node_weight[v])
            if best[v] is None or cand.cycles_all_miss > best[v].cycles_all_miss:
                best[v] = cand
    if result is None:
        raise ValueError(f"{name}: no path to a return (a function that never returns)")
    memo[name] = result
    return result


def _topological(succ: list[set[int]]) -> list[int] | None:
    """Kahn's order of a graph given by successor sets; None if it has a cycle."""
    indegree = [0] * len(succ)
    for vs in succ:
        for v in vs:
            indegree[v] += 1
    ready = [u for u, d in enumerate(indegree) if d == 0]
    order = []
    while ready:
        u = ready.pop()
        order.append(u)
        for v in succ[u]:
            indegree[v] -= 1
            if indegree[v] == 0:
                ready.append(v)
    return order if len(order) == len(succ) else None


def _callee(insn: Insn, name: str) -> str | None:
    """The function a bl or a tail-call branch goes to, if any."""
    t = insn.target
    if t is None or t[1] == name:
        return None
    if insn.mnemonic in CALLS or BRANCH_RE.match(insn.mnemonic):
        return t[1]
    return None


def _add(a: Bound, b: Bound) -> Bound:
    return Bound(a.instructions + b.instructions, a.cycles_no_wait + b.cycles_no_wait,
                 a.cycles_all_miss + b.cycles_all_miss)
