"""Safe arithmetic expressions for derived parameters and plot contours.

A sweep file may define a parameter by a formula of others (``N0 = "1800 / mu"``).
The formula comes from a file, so it is never handed to ``eval``: it is parsed
with :func:`ast.parse` and only a small arithmetic grammar is accepted

* numbers (``2``, ``0.5``, ``1e-3``); not booleans, complex numbers or strings,
* names: the parameter names the caller allows, and the constants ``pi``, ``e``
  (a parameter of the same name takes precedence over a constant),
* ``+ - * / **`` between operands, unary ``+`` and ``-``, parentheses,
* calls, by bare name and with positional arguments only, of
  ``sqrt exp log log10 sin cos tan arcsin/asin arccos/acos arctan/atan
  sinh cosh tanh abs hypot(a, b) min(a, b, ...) max(a, b, ...)``.

Everything else (attributes, subscripts, lambdas, comprehensions, keyword
arguments, comparisons, strings...) raises :class:`~squealjax.errors.SpecError`
quoting the text and naming the construct. The accepted tree is evaluated by
walking it with numpy in float64, with numpy broadcasting; invalid operations
(``sqrt(-1)``, ``1/0``) give NaN or inf rather than raising, so callers check
the result (see :func:`squealjax.sweep.grid.check_chunk_values`).
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field

import numpy as np

from squealjax.errors import SpecError

#: Longest accepted expression text, in characters.
MAX_LENGTH = 1000
#: Deepest accepted nesting of operations (the syntax tree's depth).
MAX_DEPTH = 50

#: Named constants usable in expressions.
CONSTANTS: dict[str, float] = {"pi": math.pi, "e": math.e}

#: Functions callable in expressions: name -> (numpy function, min args, max args).
FUNCTIONS: dict[str, tuple[Callable[..., np.ndarray], int, int | None]] = {
    "sqrt": (np.sqrt, 1, 1),
    "exp": (np.exp, 1, 1),
    "log": (np.log, 1, 1),
    "log10": (np.log10, 1, 1),
    "sin": (np.sin, 1, 1),
    "cos": (np.cos, 1, 1),
    "tan": (np.tan, 1, 1),
    "arcsin": (np.arcsin, 1, 1),
    "asin": (np.arcsin, 1, 1),
    "arccos": (np.arccos, 1, 1),
    "acos": (np.arccos, 1, 1),
    "arctan": (np.arctan, 1, 1),
    "atan": (np.arctan, 1, 1),
    "sinh": (np.sinh, 1, 1),
    "cosh": (np.cosh, 1, 1),
    "tanh": (np.tanh, 1, 1),
    "abs": (np.abs, 1, 1),
    "hypot": (np.hypot, 2, 2),
    "min": (np.minimum, 2, None),
    "max": (np.maximum, 2, None),
}

_BINARY: dict[type, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.true_divide,
    ast.Pow: np.power,
}
_UNARY: dict[type, Callable[[np.ndarray], np.ndarray]] = {ast.UAdd: np.positive, ast.USub: np.negative}

_OPERATOR_TEXT = {
    ast.FloorDiv: "//",
    ast.Mod: "%",
    ast.MatMult: "@",
    ast.BitAnd: "&",
    ast.BitOr: "|",
    ast.BitXor: "^",
    ast.LShift: "<<",
    ast.RShift: ">>",
    ast.Not: "not",
    ast.Invert: "~",
}

_GRAMMAR = (
    "allowed: numbers, parameter names, pi, e, + - * / **, unary -, parentheses and calls of "
    + ", ".join(FUNCTIONS)
)


def _construct(node: ast.AST) -> str:
    """A few words naming a rejected syntax node."""
    if isinstance(node, ast.Attribute):
        return f"attribute access ('.{node.attr}')"
    if isinstance(node, ast.Subscript):
        return "subscript ('[...]')"
    if isinstance(node, ast.Lambda):
        return "lambda"
    if isinstance(node, (ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp)):
        return "comprehension"
    if isinstance(node, ast.Constant):
        if isinstance(node.value, str):
            return f"string {node.value!r}"
        if isinstance(node.value, bool):
            return f"boolean {node.value!r}"
        if isinstance(node.value, complex):
            return f"complex number {node.value!r}"
        if isinstance(node.value, bytes):
            return f"bytes {node.value!r}"
        return f"constant {node.value!r}"
    if isinstance(node, ast.JoinedStr):
        return "f-string"
    if isinstance(node, ast.Compare):
        return "comparison"
    if isinstance(node, ast.BoolOp):
        return "'and'/'or'"
    if isinstance(node, ast.IfExp):
        return "conditional expression ('if ... else')"
    if isinstance(node, ast.NamedExpr):
        return "assignment expression (':=')"
    if isinstance(node, (ast.List, ast.Tuple, ast.Set, ast.Dict)):
        return f"{type(node).__name__.lower()} display"
    if isinstance(node, ast.Starred):
        return "starred argument ('*')"
    if isinstance(node, (ast.Await, ast.Yield, ast.YieldFrom)):
        return f"'{type(node).__name__.lower()}'"
    if isinstance(node, (ast.BinOp, ast.UnaryOp)):
        op = type(node.op)
        return f"operator {_OPERATOR_TEXT.get(op, op.__name__)!r}"
    return f"{type(node).__name__} syntax"


@dataclass(frozen=True)
class Expression:
    """A parsed, validated arithmetic expression.

    Attributes:
        text: the expression as written.
        names: the parameter names it uses (constants ``pi``, ``e`` excluded
            unless ``allowed`` contained them).

    Build with :meth:`parse`; evaluate with :meth:`evaluate`.
    """

    text: str
    names: frozenset[str]
    _tree: ast.expr = field(repr=False, compare=False)

    @classmethod
    def parse(cls, text: str, allowed: Collection[str]) -> Expression:
        """Parse and validate ``text``; names must be in ``allowed`` (or ``pi``, ``e``).

        Raises:
            SpecError: quoting ``text`` and naming what is not allowed (an
                unknown name lists the allowed names; a syntax error gives the
                column).
        """
        if not isinstance(text, str):
            raise SpecError(f"an expression must be a string, got {text!r} ({type(text).__name__})")
        if len(text) > MAX_LENGTH:
            raise SpecError(
                f"expression {text[:40]!r}... is {len(text)} characters long; at most {MAX_LENGTH} are allowed"
            )
        if not text.strip():
            raise SpecError(f"expression {text!r} is empty; write a formula such as '1800 / mu'")
        try:
            tree = ast.parse(text.strip(), mode="eval").body
        except SyntaxError as exc:
            indent = len(text) - len(text.lstrip())
            where = f" at column {exc.offset + indent}" if exc.offset else ""
            raise SpecError(f"expression {text!r} is not valid syntax{where}: {exc.msg}") from None
        except (RecursionError, MemoryError):
            raise SpecError(f"expression {text[:40]!r}... is too deeply nested") from None
        except ValueError as exc:  # e.g. a null character
            raise SpecError(f"expression {text!r} is not valid: {exc}") from None
        allowed = frozenset(allowed)
        names: set[str] = set()
        _Validator(text, allowed, names).check(tree, 1)
        return cls(text, frozenset(names), tree)

    @property
    def canonical(self) -> str:
        """The expression re-printed from its syntax tree (whitespace and
        redundant parentheses normalised): equal for equal formulas."""
        return ast.unparse(self._tree)

    def evaluate(self, env: Mapping[str, np.ndarray | float]) -> np.ndarray:
        """Value of the expression, float64, broadcasting the values in ``env``.

        Args:
            env: ``{name: scalar or array}`` holding every name in :attr:`names`.

        Returns:
            float64 array of the broadcast shape of the values used (0-d if
            all are scalars). NaN/inf where an operation is invalid.
        """
        with np.errstate(all="ignore"):
            return np.asarray(self._eval(self._tree, env), dtype=np.float64)

    def _eval(self, node: ast.expr, env: Mapping[str, np.ndarray | float]) -> np.ndarray:
        if isinstance(node, ast.Constant):
            return np.float64(node.value)
        if isinstance(node, ast.Name):
            if node.id in self.names:
                try:
                    value = env[node.id]
                except KeyError:
                    raise SpecError(f"expression {self.text!r}: no value given for {node.id!r}") from None
                return np.asarray(value, dtype=np.float64)
            return np.float64(CONSTANTS[node.id])
        if isinstance(node, ast.BinOp):
            return _BINARY[type(node.op)](self._eval(node.left, env), self._eval(node.right, env))
        if isinstance(node, ast.UnaryOp):
            return _UNARY[type(node.op)](self._eval(node.operand, env))
        if isinstance(node, ast.Call):
            fn, _, _ = FUNCTIONS[node.func.id]
            args = [self._eval(a, env) for a in node.args]
            result = args[0]
            if len(args) == 1:
                return fn(result)
            for a in args[1:]:  # min/max of several arguments: pairwise
                result = fn(result, a)
            return result
        raise AssertionError(f"unvalidated node {node!r}")  # pragma: no cover


class _Validator:
    """Walks a syntax tree, rejecting anything outside the grammar."""

    def __init__(self, text: str, allowed: frozenset[str], names: set[str]) -> None:
        self.text = text
        self.allowed = allowed
        self.names = names

    def fail(self, what: str) -> SpecError:
        return SpecError(f"expression {self.text!r}: {what} is not allowed ({_GRAMMAR})")

    def check(self, node: ast.AST, depth: int) -> None:
        if depth > MAX_DEPTH:
            raise SpecError(f"expression {self.text!r} is nested more than {MAX_DEPTH} levels deep; simplify it")
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise self.fail(_construct(node))
            try:
                as_float = float(value)
            except OverflowError:
                raise SpecError(f"expression {self.text!r}: the number {value} is too large for float64") from None
            if not math.isfinite(as_float):
                raise SpecError(f"expression {self.text!r}: the number {value!r} is not finite")
            node.value = as_float  # evaluated as float64, never as a Python int
            return
        if isinstance(node, ast.Name):
            if node.id in self.allowed:
                self.names.add(node.id)
                return
            if node.id in CONSTANTS:
                return
            hint = f"; {node.id!r} is a function: call it, e.g. {node.id}(x)" if node.id in FUNCTIONS else ""
            raise SpecError(
                f"expression {self.text!r}: unknown name {node.id!r}{hint}; allowed names: "
                f"{', '.join(sorted(self.allowed)) or '(none)'} and the constants pi, e"
            )
        if isinstance(node, ast.BinOp):
            if type(node.op) not in _BINARY:
                raise self.fail(_construct(node))
            self.check(node.left, depth + 1)
            self.check(node.right, depth + 1)
            return
        if isinstance(node, ast.UnaryOp):
            if type(node.op) not in _UNARY:
                raise self.fail(_construct(node))
            self.check(node.operand, depth + 1)
            return
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name):
                raise self.fail(_construct(node.func))
            name = node.func.id
            if name not in FUNCTIONS:
                raise SpecError(
                    f"expression {self.text!r}: unknown function {name!r}; allowed functions: {', '.join(FUNCTIONS)}"
                )
            if node.keywords:
                raise self.fail(f"keyword argument ({node.keywords[0].arg or '**'}=...) in {name}()")
            _, lo, hi = FUNCTIONS[name]
            n = len(node.args)
            if n < lo or (hi is not None and n > hi):
                want = f"{lo}" if lo == hi else f"at least {lo}"
                raise SpecError(
                    f"expression {self.text!r}: {name}() takes {want} argument{'s' if (hi or 2) > 1 else ''}, got {n}"
                )
            for a in node.args:
                self.check(a, depth + 1)
            return
        raise self.fail(_construct(node))


__all__ = ["CONSTANTS", "FUNCTIONS", "MAX_DEPTH", "MAX_LENGTH", "Expression"]
