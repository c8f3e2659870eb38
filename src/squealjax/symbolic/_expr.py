"""A safe parser for the expressions of a mechanics description.

Expressions are written in Python syntax (``-r*N.y + h/2*D.z``,
``k1*cos(alpha1)**2``) but are never executed: the text is parsed with
:mod:`ast` and only numbers, names, ``+ - * / **``, unary minus, the axes of
reference frames (``N.x``, ``A.y``, ``D.z``) and a few functions are turned
into sympy objects. Anything else is an error that names the bad piece.
"""

from __future__ import annotations

import ast
from collections.abc import Mapping

import sympy as sp

from squealjax.symbolic.errors import DescriptionError

FUNCTIONS = {
    "sin": sp.sin,
    "cos": sp.cos,
    "tan": sp.tan,
    "asin": sp.asin,
    "acos": sp.acos,
    "atan": sp.atan,
    "atan2": sp.atan2,
    "sqrt": sp.sqrt,
    "exp": sp.exp,
    "log": sp.log,
    "sinh": sp.sinh,
    "cosh": sp.cosh,
    "tanh": sp.tanh,
    "Abs": sp.Abs,
}
CONSTANTS = {"pi": sp.pi}
AXES = {"x": "x", "y": "y", "z": "z"}

_BINOPS = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a**b,
}


def parse(text: object, namespace: Mapping[str, object], *, where: str = "expression") -> object:
    """Turn ``text`` into a sympy expression (or a sympy.physics.vector Vector).

    Args:
        text: the expression, as a string (numbers are accepted as well).
        namespace: ``{name: sympy object}``; frames map to ReferenceFrame
            objects and are usable only through their axes ``F.x, F.y, F.z``.
        where: what the expression is, for error messages.
    """
    if isinstance(text, bool):
        raise DescriptionError(f"{where}: expected an expression, got {text!r}")
    if isinstance(text, int):
        return sp.Integer(text)
    if isinstance(text, float):
        return sp.Float(repr(text))
    if not isinstance(text, str):
        raise DescriptionError(f"{where}: expected an expression as a string, got {text!r}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise DescriptionError(f"{where}: {text!r} is not a valid expression ({exc.msg})") from None
    return _Evaluator(namespace, where, text).visit(tree.body)


class _Evaluator:
    def __init__(self, namespace: Mapping[str, object], where: str, text: str):
        self.namespace = namespace
        self.where = where
        self.text = text

    def fail(self, what: str) -> DescriptionError:
        return DescriptionError(f"{self.where}: {what} in {self.text!r}")

    def visit(self, node: ast.AST) -> object:
        from sympy.physics.vector import ReferenceFrame, Vector

        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise self.fail(f"only numbers are allowed as literals, not {node.value!r}")
            return sp.Integer(node.value) if isinstance(node.value, int) else sp.Float(repr(node.value))
        if isinstance(node, ast.Name):
            if node.id in self.namespace:
                value = self.namespace[node.id]
                if isinstance(value, ReferenceFrame):
                    raise self.fail(f"frame {node.id!r} can only be used through its axes ({node.id}.x, .y, .z)")
                return value
            if node.id in CONSTANTS:
                return CONSTANTS[node.id]
            raise self.fail(f"unknown name {node.id!r} (declare it as a parameter, coordinate, frame or point)")
        if isinstance(node, ast.Attribute):
            if not isinstance(node.value, ast.Name):
                raise self.fail("only frame axes such as N.x may use '.'")
            frame = self.namespace.get(node.value.id)
            if not isinstance(frame, ReferenceFrame):
                raise self.fail(f"{node.value.id!r} is not a frame, so {node.value.id}.{node.attr} is undefined")
            if node.attr not in AXES:
                raise self.fail(f"frame axes are x, y and z, not {node.attr!r}")
            return getattr(frame, AXES[node.attr])
        if isinstance(node, ast.UnaryOp):
            operand = self.visit(node.operand)
            if isinstance(node.op, ast.USub):
                return -operand
            if isinstance(node.op, ast.UAdd):
                return operand
            raise self.fail("only unary + and - are allowed")
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                raise self.fail(f"operator {type(node.op).__name__} is not allowed (use + - * / **)")
            left, right = self.visit(node.left), self.visit(node.right)
            lv, rv = isinstance(left, Vector), isinstance(right, Vector)
            if isinstance(node.op, ast.Pow) and (lv or rv):
                raise self.fail("a vector cannot be raised to a power")
            if isinstance(node.op, (ast.Add, ast.Sub)) and lv != rv:
                zero_scalar = (not lv and left == 0) or (not rv and right == 0)
                if not zero_scalar:
                    raise self.fail("a vector and a scalar cannot be added")
                if not lv:
                    left = Vector(0)
                else:
                    right = Vector(0)
            if isinstance(node.op, ast.Mult) and lv and rv:
                raise self.fail("two vectors cannot be multiplied (there is no dot or cross product here)")
            if isinstance(node.op, ast.Div) and rv:
                raise self.fail("cannot divide by a vector")
            return op(left, right)
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                name = node.func.id if isinstance(node.func, ast.Name) else "this call"
                raise self.fail(f"unknown function {name!r}; allowed: {', '.join(sorted(FUNCTIONS))}")
            if node.keywords:
                raise self.fail("functions take positional arguments only")
            args = [self.visit(a) for a in node.args]
            if any(isinstance(a, Vector) for a in args):
                raise self.fail(f"{node.func.id}() of a vector is undefined")
            try:
                return FUNCTIONS[node.func.id](*args)
            except TypeError as exc:
                raise self.fail(f"bad arguments to {node.func.id}(): {exc}") from None
        raise self.fail(f"{type(node).__name__} is not allowed in an expression")
