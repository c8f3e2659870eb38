"""Which LAPACK calls of an optimised XLA program may run at the same time.

Reads the text of an optimised HLO module (``jax.jit(f).lower(...).compile()
.as_text()``, or a ``*after_optimizations.txt`` file of ``--xla_dump_to``)
on its own, without squealjax: per computation (the entry, loop bodies,
branches), an instruction is a *LAPACK node* if it is a custom call to one of
jaxlib's LAPACK kernels or calls a computation that contains one (a while
loop, a conditional, a call); two LAPACK nodes are *ordered* if one is among
the other's operands, transitively (control predecessors count too). XLA's
CPU runtime may run unordered nodes at once, which can deadlock its thread
pool (``squealjax.kernels.lapack_order``).
"""

from __future__ import annotations

import re

_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_NAME = re.compile(r"%?([\w.\-]+)")


def computations(text: str) -> dict[str, dict[str, str]]:
    """``{computation: {instruction: the text right of its '='}}``."""
    out: dict[str, dict[str, str]] = {}
    current = None
    for line in text.splitlines():
        if current is None:
            m = _COMPUTATION.match(line)
            if m and not line.startswith("HloModule"):
                current = m.group(1)
                out[current] = {}
            continue
        if line.strip() == "}":
            current = None
            continue
        m = _INSTRUCTION.match(line)
        if m:
            out[current][m.group(1)] = m.group(2)
    return out


def _is_lapack_call(rhs: str) -> bool:
    return "custom-call(" in rhs and re.search(r'custom_call_target="lapack_', rhs) is not None


def lapack_call_count(text: str) -> int:
    """The number of LAPACK custom calls in the module, in all its computations."""
    return sum(_is_lapack_call(rhs) for comp in computations(text).values() for rhs in comp.values())


def _reachable(start: str, operands: dict[str, set[str]]) -> set[str]:
    """Every instruction ``start`` depends on, through its operands."""
    seen, todo = set(), [start]
    while todo:
        for o in operands[todo.pop()]:
            if o not in seen:
                seen.add(o)
                todo.append(o)
    return seen


def unordered_lapack_calls(text: str) -> list[tuple[str, str, str]]:
    """``(computation, a, b)`` for each pair of LAPACK nodes that no operand
    path orders; empty where every LAPACK call runs after the one before."""
    comps = computations(text)
    contains: dict[str, bool] = {}

    def has_lapack(name: str) -> bool:
        if name not in contains:
            contains[name] = False  # a cycle cannot occur; this guards the recursion anyway
            contains[name] = any(is_node(name, rhs) for rhs in comps[name].values())
        return contains[name]

    def is_node(comp: str, rhs: str) -> bool:
        return _is_lapack_call(rhs) or any(
            t in comps and t != comp and has_lapack(t) for t in _NAME.findall(rhs))

    pairs = []
    for comp, instructions in comps.items():
        operands = {n: {t for t in _NAME.findall(rhs) if t in instructions and t != n}
                    for n, rhs in instructions.items()}
        nodes = [n for n, rhs in instructions.items() if is_node(comp, rhs)]
        before = {n: _reachable(n, operands) for n in nodes}
        for i, a in enumerate(nodes):
            for b in nodes[i + 1:]:
                if a not in before[b] and b not in before[a]:
                    pairs.append((comp, a, b))
    return pairs
