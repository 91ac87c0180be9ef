"""Model equations as text, parsed by a whitelist grammar into CasADi expressions.

A config's ``dynamics:`` and ``outputs:`` are strings such as
``(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)``. They are never evaluated as Python:
:func:`parse_expression` reads them with ``ast.parse(mode="eval")`` and walks the tree,
accepting only these nodes (anything else is refused with the field and the column)::

    expression := number | name | expression op expression | - expression | + expression
                | function "(" expression {"," expression} ")" | "(" expression ")"
    op         := + | - | * | / | **
    function   := sin cos tan exp log sqrt tanh abs sign atan2 min max

``name`` must be one of the declared symbols (states, inputs, parameters); an unknown one
gets a did-you-mean (:mod:`difflib`). ``atan2`` takes two arguments, ``min`` and ``max`` two
or more, every other function one. Each accepted node builds the matching CasADi ``SX``
operation, so Jacobians of the result come by automatic differentiation.

Errors are ``ValueError("<field>: ...")`` on one line, ``<field>`` being the dotted config
field the caller passes (``plant.dynamics.omega``).
"""

from __future__ import annotations

import ast
import difflib
import math
from collections.abc import Callable, Mapping

import casadi as ca

# name -> (CasADi operation, number of arguments: an int, or None for "two or more")
FUNCTIONS: dict[str, tuple[Callable, int | None]] = {
    "sin": (ca.sin, 1),
    "cos": (ca.cos, 1),
    "tan": (ca.tan, 1),
    "exp": (ca.exp, 1),
    "log": (ca.log, 1),
    "sqrt": (ca.sqrt, 1),
    "tanh": (ca.tanh, 1),
    "abs": (ca.fabs, 1),
    "sign": (ca.sign, 1),
    "atan2": (ca.atan2, 2),
    "min": (ca.fmin, None),
    "max": (ca.fmax, None),
}

_BINARY: dict[type, Callable] = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a**b,
}
_BINARY_TEXT = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
# Python operators the grammar does not have, named so the message can say which
_REFUSED_OPERATORS = {
    ast.FloorDiv: "//",
    ast.Mod: "%",
    ast.MatMult: "@",
    ast.BitXor: "^ (for a power write **)",
    ast.BitAnd: "&",
    ast.BitOr: "|",
    ast.LShift: "<<",
    ast.RShift: ">>",
}

MAX_EXPRESSION_LENGTH = 10_000  # characters of one expression


def did_you_mean(name: str, known: list[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest known name, or an empty string."""
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def parse_expression(text: str, symbols: Mapping[str, ca.SX], field: str) -> ca.SX:
    """The CasADi expression of ``text`` over ``symbols`` (scalar SX by name).

    Raises ``ValueError("<field>: ...")``, one line, for anything outside the grammar of
    the module docstring: a syntax error (with its column), an unknown name (with a
    did-you-mean), a function called with the wrong number of arguments, a non-finite
    number, or a Python construct the grammar lacks.
    """
    if isinstance(text, bool) or not isinstance(text, str | int | float):
        raise ValueError(f"{field}: must be an expression (text or a number), got {text!r}")
    source = str(text).strip()
    if not source:
        raise ValueError(f"{field}: is empty; write an expression such as 'omega'")
    if len(source) > MAX_EXPRESSION_LENGTH:
        raise ValueError(
            f"{field}: is {len(source)} characters long; at most {MAX_EXPRESSION_LENGTH}"
        )
    if "\n" in source:
        raise ValueError(f"{field}: must be one line, got {source.count(chr(10)) + 1} lines")
    try:
        tree = ast.parse(source, mode="eval")
    except SyntaxError as exc:
        column = exc.offset if exc.offset is not None else 0
        reason = (exc.msg or "invalid syntax").split("\n")[0]
        raise ValueError(
            f"{field}: syntax error at column {column} of {source!r}: {reason}"
        ) from None
    return _Builder(source, symbols, field).build(tree.body)


class _Builder:
    def __init__(self, source: str, symbols: Mapping[str, ca.SX], field: str) -> None:
        self.source = source
        self.symbols = symbols
        self.field = field

    def fail(self, node: ast.AST, what: str, tail: str = "") -> ValueError:
        column = getattr(node, "col_offset", -1) + 1
        return ValueError(f"{self.field}: {what} at column {column} of {self.source!r}{tail}")

    def build(self, node: ast.AST) -> ca.SX:
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.fail(node, f"{value!r} is not a number")
            if not math.isfinite(float(value)):
                raise self.fail(node, f"the number {value!r} is not finite")
            return ca.SX(float(value))
        if isinstance(node, ast.Name):
            if node.id in self.symbols:
                return self.symbols[node.id]
            if node.id in FUNCTIONS:
                raise self.fail(node, f"{node.id} is a function: write {node.id}(...)")
            known = sorted(self.symbols)
            raise self.fail(
                node,
                f"unknown name {node.id!r}{did_you_mean(node.id, known + sorted(FUNCTIONS))}",
                f"; the declared names are {', '.join(known)}",
            )
        if isinstance(node, ast.BinOp):
            operation = _BINARY.get(type(node.op))
            if operation is None:
                text = _REFUSED_OPERATORS.get(type(node.op), type(node.op).__name__)
                raise self.fail(node, f"operator {text} is not allowed (+ - * / ** only)")
            return operation(self.build(node.left), self.build(node.right))
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, ast.USub):
                return -self.build(node.operand)
            if isinstance(node.op, ast.UAdd):
                return self.build(node.operand)
            raise self.fail(node, "only unary minus and plus are allowed")
        if isinstance(node, ast.Call):
            return self.call(node)
        refused = {
            ast.Compare: "a comparison",
            ast.BoolOp: "and/or",
            ast.IfExp: "if/else",
            ast.Attribute: "an attribute (a.b)",
            ast.Subscript: "indexing (a[...])",
            ast.Lambda: "lambda",
            ast.Tuple: "a tuple",
            ast.List: "a list",
        }.get(type(node), type(node).__name__)
        raise self.fail(node, f"{refused} is not allowed in an expression")

    def call(self, node: ast.Call) -> ca.SX:
        if not isinstance(node.func, ast.Name):
            raise self.fail(node, "only the listed functions may be called")
        name = node.func.id
        if name not in FUNCTIONS:
            hint = did_you_mean(name, sorted(FUNCTIONS))
            raise self.fail(
                node, f"unknown function {name!r}{hint}", f"; allowed: {', '.join(FUNCTIONS)}"
            )
        if node.keywords:
            raise self.fail(node, f"{name}() takes no keyword arguments")
        if any(isinstance(a, ast.Starred) for a in node.args):
            raise self.fail(node, f"{name}() takes no *arguments")
        operation, arity = FUNCTIONS[name]
        count = len(node.args)
        if arity is None and count < 2:
            raise self.fail(node, f"{name}() takes two or more arguments, got {count}")
        if arity is not None and count != arity:
            plural = "argument" if arity == 1 else "arguments"
            raise self.fail(node, f"{name}() takes {arity} {plural}, got {count}")
        args = [self.build(a) for a in node.args]
        if arity is None:  # min/max of several: fold pairwise
            out = args[0]
            for a in args[1:]:
                out = operation(out, a)
            return out
        return operation(*args)
