"""Requirements over per-draw columns as safe expressions: ``"settle_step >= 0 and peak_ratio < 1e3"``.

``parse_predicate`` parses with ``ast`` and walks the tree, allowing only column names, numbers, arithmetic,
comparisons and and/or/not; nothing is ever passed to ``eval``. The result is evaluated element-wise on numpy
columns, every one as float64: integer columns (``settle_step``, ``d``) then never wrap around in a product, and
``k0 ** -1`` is a number, not numpy's refusal of negative integer powers. The integers a sweep writes
(steps, delays, indices below 2^53) are exact in float64.
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Mapping

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES

__all__ = ["OUTCOME_CONSTANTS", "Predicate", "parse_predicate"]


_BINARY = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.true_divide,
    ast.FloorDiv: np.floor_divide,
    ast.Mod: np.mod,
    ast.Pow: np.power,
}
_COMPARE = {
    ast.Lt: operator.lt,
    ast.LtE: operator.le,
    ast.Gt: operator.gt,
    ast.GtE: operator.ge,
    ast.Eq: operator.eq,
    ast.NotEq: operator.ne,
}
_UNARY = {ast.USub: np.negative, ast.UAdd: np.positive, ast.Not: np.logical_not}
#: Names a predicate may use besides the columns: each outcome's index (``outcome == diverged``).
OUTCOME_CONSTANTS = {name: i for i, name in enumerate(OUTCOMES)}
_MAX_EXPRESSION = 2000
_LARGEST = int(np.finfo(np.float64).max)
_MAX_DEPTH = 50


def _describe(node: ast.AST) -> str:
    kinds = {
        ast.Attribute: "attribute access",
        ast.Call: "function calls",
        ast.Subscript: "subscripts",
        ast.Lambda: "lambdas",
        ast.IfExp: "conditional expressions",
        ast.NamedExpr: "assignments",
        ast.Starred: "starred expressions",
    }
    for kind, text in kinds.items():
        if isinstance(node, kind):
            return text
    if isinstance(node, (ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp)):
        return "comprehensions"
    if isinstance(node, ast.Compare):
        return "'in' / 'is' comparisons"
    return f"{type(node).__name__} nodes"


class Predicate:
    """A parsed, checked requirement over per-draw columns; call it on a columns dict for a boolean array.

    Build it with ``parse_predicate``. ``names`` is the set of column names it reads, ``text`` its source.
    """

    def __init__(self, text: str, tree: ast.Expression, names: frozenset[str]):
        self.text = text
        self._tree = tree
        self.names = names

    def __repr__(self) -> str:
        return f"Predicate({self.text!r})"

    def __call__(self, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        missing = sorted(self.names - set(columns))
        if missing:
            raise ValueError(f"requirement {self.text!r} uses unknown column(s) {', '.join(missing)}")
        n = len(next(iter(columns.values()))) if columns else 0
        try:
            with np.errstate(all="ignore"):
                value = np.asarray(self._eval(self._tree.body, columns))
            return np.broadcast_to(value.astype(bool), (n,)).copy()
        except (ArithmeticError, TypeError, ValueError) as err:  # columns that are not numbers, or not of one length
            raise ValueError(f"requirement {self.text!r} cannot be evaluated: {err}") from None

    def _eval(self, node, columns):
        if isinstance(node, ast.BoolOp):
            combine = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
            values = [np.asarray(self._eval(v, columns), dtype=bool) for v in node.values]
            out = values[0]
            for v in values[1:]:
                out = combine(out, v)
            return out
        if isinstance(node, ast.UnaryOp):
            return _UNARY[type(node.op)](self._eval(node.operand, columns))
        if isinstance(node, ast.BinOp):
            return _BINARY[type(node.op)](self._eval(node.left, columns), self._eval(node.right, columns))
        if isinstance(node, ast.Compare):
            left = self._eval(node.left, columns)
            out = None
            for op, comparator in zip(node.ops, node.comparators, strict=True):
                right = self._eval(comparator, columns)
                part = _COMPARE[type(op)](left, right)
                out = part if out is None else np.logical_and(out, part)
                left = right
            return out
        if isinstance(node, ast.Name):
            if node.id in columns:
                return np.asarray(columns[node.id], dtype=np.float64)
            return np.float64(OUTCOME_CONSTANTS[node.id])
        return np.float64(node.value) if not isinstance(node.value, bool) else np.bool_(node.value)


def _boolean(node) -> bool:
    """Whether a node yields truth values (comparisons and their and/or/not combinations, True/False)."""
    if isinstance(node, ast.Compare):
        return True
    if isinstance(node, ast.BoolOp):
        return all(_boolean(v) for v in node.values)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        return _boolean(node.operand)
    return isinstance(node, ast.Constant) and isinstance(node.value, bool)


def parse_predicate(text: str, names=None) -> Predicate:
    """Parse a requirement such as ``"settle_step <= 300 and settle_step >= 0"`` without evaluating any code.

    Allowed: column names (``names``, when given, is the set of known ones) and the outcome names of
    ``jaxdelay.OUTCOMES`` (``converged`` = 0, ...) as constants; numbers and ``True``/``False``; the
    arithmetic ``+ - * / // % **`` and unary ``- +``; comparisons ``< <= > >= == !=`` (chains included);
    ``and``, ``or``, ``not``. The whole expression and every operand of ``and``/``or``/``not`` must be a
    truth value (a comparison or a combination of comparisons). It is evaluated element-wise on numpy
    columns (``and`` is ``numpy.logical_and``); a NaN makes a comparison false, so the draw fails.

    Anything else (attribute access, calls, subscripts, strings, lambdas, ``in``, ``is``, unknown names) is a
    ``ValueError`` naming it: the expression is parsed with ``ast`` and walked, never passed to ``eval``.
    """
    if not isinstance(text, str):
        raise ValueError(f"a requirement must be a string expression, got {type(text).__name__}")
    if len(text) > _MAX_EXPRESSION:
        raise ValueError(f"requirement is too long ({len(text)} characters, at most {_MAX_EXPRESSION})")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        raise ValueError(f"requirement {text!r} is not a valid expression: {err.msg}") from None
    known = None if names is None else set(names)
    used: set[str] = set()

    def check(node, depth):
        if depth > _MAX_DEPTH:
            raise ValueError(f"requirement {text!r} is nested too deeply")
        if isinstance(node, ast.Expression):
            return check(node.body, depth + 1)
        if isinstance(node, ast.BoolOp):
            for v in node.values:
                if not _boolean(v):
                    raise ValueError(f"requirement {text!r}: each side of and/or must be a comparison")
                check(v, depth + 1)
            return None
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            if isinstance(node.op, ast.Not) and not _boolean(node.operand):
                raise ValueError(f"requirement {text!r}: 'not' must apply to a comparison")
            return check(node.operand, depth + 1)
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            check(node.left, depth + 1)
            return check(node.right, depth + 1)
        if isinstance(node, ast.Compare) and all(type(op) in _COMPARE for op in node.ops):
            check(node.left, depth + 1)
            for c in node.comparators:
                check(c, depth + 1)
            return None
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load):
            if known is not None and node.id not in known and node.id not in OUTCOME_CONSTANTS:
                raise ValueError(
                    f"requirement {text!r} uses unknown name {node.id!r}; known columns: {', '.join(sorted(known))}"
                )
            if node.id not in OUTCOME_CONSTANTS or (known is not None and node.id in known):
                used.add(node.id)
            return None
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):  # bool is an int: True/False
            if isinstance(node.value, int) and abs(node.value) > _LARGEST:  # evaluated as float64
                raise ValueError(f"requirement {text!r}: a number beyond float64's range (about 1.8e308)")
            return None
        if isinstance(node, ast.Constant):
            raise ValueError(f"requirement {text!r}: only numbers are allowed as constants, got {node.value!r}")
        raise ValueError(
            f"requirement {text!r}: {_describe(node)} are not allowed (only column names, numbers, "
            "arithmetic, comparisons and and/or/not)"
        )

    check(tree, 0)
    if not _boolean(tree.body):
        raise ValueError(
            f"requirement {text!r} must be a comparison (or comparisons joined by and/or/not), not a number"
        )
    return Predicate(text.strip(), tree, frozenset(used))
