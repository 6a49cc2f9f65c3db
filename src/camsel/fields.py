"""Field types of the wire schema (SPEC §10; docs/protocol.md §4–§5): each one checks itself and
describes itself.

A message kind is declared (in :mod:`camsel.schema`) as an ordered tuple of checks: fields
(:class:`Int`, :class:`Number`, :class:`Choice`, :class:`IntList`, :class:`Offsets`,
:class:`IdSet`, :class:`Array`, :class:`Map`, :class:`Flag`, :class:`StrList`, :class:`IdStr`,
:class:`Records`, :class:`Custom`), cross-field :class:`Rule` s, optional :class:`Group` s, and
:class:`Doc` entries that are documented but never checked. :class:`Kind` runs the checks in
declared order; the same declaration renders the field tables of docs/protocol.md (:meth:`rows`).

**Dimensions.** A check reads and binds named sizes in a per-message context ``ctx`` (a dict):
the receiver's limits ``N`` (cameras), ``M`` (markers), ``V`` (voxels) — None when not given,
and then not checked — and sizes bound by earlier fields, e.g. ``K`` (the message's cameras) or
``B`` (blobs). A size is written as a string: ``"K"``, ``"K+1"``, ``"N-1"``, ``"⌈V/8⌉"``. An array
axis naming a size not yet in ``ctx`` binds it.

Every failure is a :class:`camsel.codec.WireError` with a one-line message and its drop reason:
``field`` (type, structure, order), ``dtype``, ``shape`` (a count), ``range`` (a value out of
bounds), ``nonfinite``.
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from camsel.codec import WireError
from camsel.topology import KEY_CHUNK

__all__ = ["INT64_MAX", "Ctx", "Row", "Int", "Number", "Choice", "IntList", "Offsets", "IdSet",
           "Array", "Map", "Flag", "StrList", "IdStr", "Records", "Custom", "Rule", "Group", "Doc",
           "Kind", "Check", "compiled", "is_int", "int_in", "ascending"]

INT64_MAX = 2**63 - 1
Ctx = dict[str, Any]
#: One row of a field table: (field, type, shape, meaning).
Row = tuple[str, str, str, str]

_INT_TYPE = frozenset((int,))
_UNBOUND = object()
_SIZE = re.compile(r"(?:⌈(\w+)/(\d+)⌉|(\w+))([+-]\d+)?")


def is_int(x: Any) -> bool:
    """A msgpack int: an ``int`` that is not a ``bool``."""
    return isinstance(x, int) and not isinstance(x, bool)


def ascending(x: list[int]) -> bool:
    """Whether the ints ``x`` are strictly ascending (compared in C: no generator per entry)."""
    return all(map(operator.lt, x, x[1:]))


def _size(text: str) -> tuple[str, int, int]:
    """``"K+1"`` → ("K", 1, 1); ``"⌈V/8⌉"`` → ("V", 0, 8): name, offset, ceil divisor."""
    m = _SIZE.fullmatch(text)
    if m is None:
        raise ValueError(f"bad size {text!r}")
    return (m[1] or m[3]), int(m[4] or 0), int(m[2] or 1)


def _text(text: str) -> str:
    """A size as the doc writes it (a real minus sign)."""
    return text.replace("-", "−")


def _bound(ctx: Ctx, size: tuple[str, int, int], default: int | None) -> int | None:
    """The value of ``size`` in ``ctx`` (``default`` when its limit was not given)."""
    v = ctx[size[0]]
    if v is None:
        return default
    return (v if size[2] == 1 else -(-v // size[2])) + size[1]


Check = Callable[[dict[str, Any], Ctx], Any]


@dataclass(frozen=True)
class _Field:
    """What every field declares: its name, whether it may be absent, and its meaning (doc).

    ``check(msg, ctx)`` returns the field's value or raises WireError. It is compiled once, when
    the field is declared (:meth:`_compile`), into a closure holding only the branches its
    declaration needs: the validator runs on every message received.
    """

    name: str
    doc: str = ""
    optional: bool = field(default=False, kw_only=True)
    check: Check = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "check", self._compile())

    def _compile(self) -> Check:
        return self._check

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> Any:
        raise NotImplementedError

    #: The doc's type of a field whose type does not depend on its declaration.
    TYPE: ClassVar[str] = ""

    def type_text(self) -> str:
        """The doc's type column: the type and its limits."""
        return self.TYPE

    def shape_text(self) -> str:
        """The doc's shape column ("" for a scalar)."""
        return ""

    def rows(self) -> Iterator[Row]:
        """This field's row(s) of the doc's field table."""
        kind = self.type_text() + (", optional" if self.optional else "")
        yield f"`{self.name}`", kind, self.shape_text(), self.doc


def int_in(msg: dict[str, Any], name: str, lo: int, hi: int = INT64_MAX) -> int:
    """Field ``name`` of ``msg`` as an int in [lo, hi], else WireError (``field``, ``range``)."""
    x = msg.get(name)
    if x.__class__ is not int and not is_int(x):  # the exact type first: no call on the hot path
        raise WireError(f"field {name!r} is {type(x).__name__}, expected int", "field")
    if not lo <= x <= hi:
        raise WireError(f"field {name!r} = {x} outside [{lo}, {hi}]", "range")
    return x


def _limit_of(hi: int | str, default: int) -> tuple[int, tuple[str, int, int] | None]:
    """(fixed bound, size or None) of a bound declared as an int or a size (no ⌈/⌉ divisor)."""
    if isinstance(hi, int):
        return hi, None
    size = _size(hi)
    if size[2] != 1:
        raise ValueError(f"a bound cannot be {hi!r}")
    return default, size


@dataclass(frozen=True)
class Int(_Field):
    """An int in ``lo..hi``; ``hi`` an int or a size (``hi_default`` when its limit is absent).
    ``eq``: a size it must equal when known (``eq_msg`` formats ``x`` and ``want``); ``bind``:
    the size it defines."""

    lo: int = 0
    hi: int | str = INT64_MAX
    hi_default: int = INT64_MAX
    eq: str | None = None
    eq_msg: str = ""
    bind: str | None = None

    def _compile(self) -> Check:
        name, lo, optional, eq, eq_msg, bind = (self.name, self.lo, self.optional, self.eq,
                                                self.eq_msg, self.bind)
        fixed, size = _limit_of(self.hi, self.hi_default)
        more = eq is not None or bind is not None

        def check(msg: dict[str, Any], ctx: Ctx) -> int | None:
            x = msg.get(name)
            if x.__class__ is not int and not is_int(x):  # no call on the hot path
                if optional and name not in msg:
                    return None
                raise WireError(f"field {name!r} is {type(x).__name__}, expected int", "field")
            hi = fixed
            if size is not None and (v := ctx[size[0]]) is not None:
                hi = v + size[1]
            if not lo <= x <= hi:
                raise WireError(f"field {name!r} = {x} outside [{lo}, {hi}]", "range")
            if more:
                want = None if eq is None else ctx[eq]
                if want is not None and x != want:
                    raise WireError(eq_msg.format(x=x, want=want), "range")
                if bind is not None:
                    ctx[bind] = x
            return x
        return check

    def type_text(self) -> str:
        hi = "" if self.hi == INT64_MAX else _text(str(self.hi))
        eq = f", = {self.eq}" if self.eq else ""
        return f"int {self.lo}..{hi}{eq}" if hi else f"int ≥ {self.lo}{eq}"


@dataclass(frozen=True)
class Number(_Field):
    """A finite int or float ≥ ``lo`` (and ≤ ``hi`` if given, else ``hi_msg``)."""

    lo: float = 0.0
    hi: float | None = None
    hi_msg: str = ""

    def _compile(self) -> Check:
        name, lo, hi, hi_msg, optional = self.name, self.lo, self.hi, self.hi_msg, self.optional

        def check(msg: dict[str, Any], ctx: Ctx) -> float | None:
            x = msg.get(name)
            if isinstance(x, bool) or not isinstance(x, int | float):
                if optional and name not in msg:
                    return None
                raise WireError(f"field {name!r} is {type(x).__name__}, expected float", "field")
            if not math.isfinite(x):
                raise WireError(f"field {name!r} is not finite", "nonfinite")
            if x < lo:
                raise WireError(f"field {name!r} = {x} below {lo}", "range")
            if hi is not None and x > hi:
                raise WireError(hi_msg, "range")
            return float(x)
        return check

    def type_text(self) -> str:
        return f"number {self.lo:g}..{self.hi:g}" if self.hi is not None else f"number ≥ {self.lo:g}"


@dataclass(frozen=True)
class Choice(_Field):
    """A str among ``allowed``."""

    allowed: tuple[str, ...] = ()

    def _compile(self) -> Check:
        name, allowed = self.name, self.allowed

        def check(msg: dict[str, Any], ctx: Ctx) -> str:
            x = msg.get(name)
            if not isinstance(x, str) or x not in allowed:
                raise WireError(f"field {name!r} = {str(x)[:32]!r}, expected one of "
                                f"{', '.join(allowed)}", "field")
            return x
        return check

    def type_text(self) -> str:
        return "str: " + ", ".join(f"`{a}`" for a in self.allowed)


@dataclass(frozen=True)
class IntList(_Field):
    """A msgpack list of ints in ``lo..hi`` (``hi`` a size: unchecked when its limit is absent), of
    length ``length`` if given. ``bind``: the size its length defines. ``first``: a ctx value the
    first entry must equal (the list then is non-empty); ``increasing``: strictly ascending;
    ``disjoint``: no entry in that field's list. ``order_msg`` names an order failure."""

    length: str | None = None
    lo: int = 0
    hi: int | str = INT64_MAX
    bind: str | None = None
    first: str | None = None
    increasing: bool = False
    disjoint: str | None = None
    order_msg: str = ""

    def _compile(self) -> Check:
        name, lo, bind, first, increasing, disjoint = (self.name, self.lo, self.bind, self.first,
                                                       self.increasing, self.disjoint)
        fixed, size = _limit_of(self.hi, INT64_MAX)
        length = None if self.length is None else _size(self.length)
        order_msg = self.order_msg or f"field {name!r} is not strictly ascending"
        lt = operator.lt
        more = first is not None or increasing or disjoint is not None or bind is not None

        def check(msg: dict[str, Any], ctx: Ctx) -> list[int]:
            x = msg.get(name)
            # type() in C, not a generator: bools (type bool) are refused
            if not isinstance(x, list) or not _INT_TYPE.issuperset(map(type, x)):
                raise WireError(f"field {name!r} is not a list of ints", "field")
            if length is not None and len(x) != ctx[length[0]] + length[1]:
                raise WireError(f"field {name!r} has {len(x)} entries, expected "
                                f"{ctx[length[0]] + length[1]}", "shape")
            hi = fixed
            if size is not None and (v := ctx[size[0]]) is not None:
                hi = v + size[1]
            if x and (min(x) < lo or max(x) > hi):
                raise WireError(f"field {name!r} has an entry outside [{lo}, {hi}]", "range")
            if more:
                if first is not None and (not x or x[0] != ctx[first]):
                    raise WireError(f"field {name!r} must start with the host id {ctx[first]}",
                                    "field")
                if ((increasing and len(x) > 1 and not all(map(lt, x, x[1:])))
                        or (disjoint is not None and not set(x).isdisjoint(msg[disjoint]))):
                    raise WireError(order_msg, "field")
                if bind is not None:
                    ctx[bind] = len(x)
            return x
        return check

    def type_text(self) -> str:
        rng = f" ≥ {self.lo}" if self.hi == INT64_MAX else f" {self.lo}..{_text(str(self.hi))}"
        order = ", ascending" if self.increasing else ""
        return f"list of int{rng}{order}" + (f", first = `{self.first}`" if self.first else "")

    def shape_text(self) -> str:
        n = self.length or self.bind
        return f"({_text(n)},)" if n else ""


@dataclass(frozen=True)
class Offsets(IntList):
    """Segment offsets: ``length`` ints from 0 to the size ``hi`` (the segmented array's
    length), non-decreasing."""

    def _compile(self) -> Check:
        ints, name, total_of = super()._compile(), self.name, self.hi
        le = operator.le

        def check(msg: dict[str, Any], ctx: Ctx) -> list[int]:
            o = ints(msg, ctx)
            total = ctx[total_of]
            if o[0] != 0 or o[-1] != total or not all(map(le, o, o[1:])):
                raise WireError(f"field {name!r} is not 0 <= ... <= {total} non-decreasing",
                                "field")
            return o
        return check

    def type_text(self) -> str:
        return f"list of int 0..{self.hi}, non-decreasing"


@dataclass(frozen=True)
class IdSet(_Field):
    """A list of ints (``increasing``: strictly ascending) in ``0..within−1`` (``within`` a size),
    or a subset of the list field ``subset``. ``optional`` ones default to ``[]``."""

    within: str | None = None
    subset: str | None = None
    increasing: bool = False

    def _compile(self) -> Check:
        name, within, subset, increasing, optional = (self.name, self.within, self.subset,
                                                      self.increasing, self.optional)
        order = "an ascending" if increasing else "a"

        def check(msg: dict[str, Any], ctx: Ctx) -> list[int]:
            x = msg.setdefault(name, []) if optional else msg.get(name)  # a v2 peer may omit it
            bad = not isinstance(x, list) or not all(map(is_int, x)) or (
                increasing and not ascending(x))
            if not bad and x:
                bad = (not set(x) <= set(msg[subset]) if subset is not None
                       else not 0 <= min(x) <= max(x) < ctx[within])
            if bad:
                where = f"{subset!r}" if subset is not None else f"0..{ctx[within] - 1}"
                raise WireError(f"field {name!r} is not {order} list of ids in {where}", "field")
            return x
        return check

    def type_text(self) -> str:
        where = f"of `{self.subset}`" if self.subset else f"0..{self.within}−1"
        return f"list of int {where}" + (", ascending" if self.increasing else "")


@dataclass(frozen=True)
class Array(_Field):
    """A numpy array of exactly ``dtype`` and ``shape`` (ints, sizes, or None for any length);
    float elements finite unless ``finite`` is False (a later rule checks a range NaN fails).
    An axis naming a size not yet in ctx binds it."""

    dtype: str = "<f8"
    shape: tuple[int | str | None, ...] = ()
    finite: bool = True

    def _compile(self) -> Check:
        name, dtype, optional, ndim = self.name, self.dtype, self.optional, len(self.shape)
        fixed = tuple((i, s) for i, s in enumerate(self.shape) if isinstance(s, int))
        sized = tuple((i, *_size(s)) for i, s in enumerate(self.shape) if isinstance(s, str))
        finite = self.finite and dtype[1] == "f"
        expected = self._expected

        def check(msg: dict[str, Any], ctx: Ctx) -> np.ndarray | None:
            a = msg.get(name)
            if not isinstance(a, np.ndarray):
                if optional and name not in msg:
                    return None
                raise WireError(f"field {name!r} is {type(a).__name__}, expected array", "field")
            if a.dtype.str != dtype:
                raise WireError(f"field {name!r} has dtype {a.dtype.str}, expected {dtype}",
                                "dtype")
            ash = a.shape
            ok = len(ash) == ndim
            for i, s in fixed if ok else ():
                if ash[i] != s:
                    ok = False
                    break
            free = None
            for i, dim, off, div in sized if ok else ():
                v = ctx.get(dim, _UNBOUND)
                if v is _UNBOUND:
                    free = [*(free or ()), (dim, ash[i])]
                elif v is not None and (v if div == 1 else -(-v // div)) + off != ash[i]:
                    ok = False
                    break
            if not ok:
                raise WireError(f"field {name!r} has shape {tuple(ash)}, expected "
                                f"{expected(ctx)}", "shape")
            # One reduction on the hot path: a NaN or ±inf element makes the sum non-finite;
            # only then (or on an overflowing sum of finite values) is every element looked at.
            if finite and not math.isfinite(a.sum()) and not np.isfinite(a).all():
                raise WireError(f"field {name!r} has NaN or inf", "nonfinite")
            if free:
                ctx.update(free)
            return a
        return check

    def _expected(self, ctx: Ctx) -> str:
        """The shape wanted under ``ctx``, ``*`` for an axis of any length."""
        dims = [s if s is None or isinstance(s, int) else
                (None if ctx.get(_size(s)[0], _UNBOUND) is _UNBOUND else _bound(ctx, _size(s), None))
                for s in self.shape]
        return "(" + ", ".join("*" if s is None else str(s) for s in dims) + ")"

    def type_text(self) -> str:
        dtype = self.dtype.replace("|", "\\|")
        return f"array `{dtype}`" + (", finite" if self.finite and self.dtype[1] == "f" else "")

    def shape_text(self) -> str:
        dims = ["*" if s is None else _text(str(s)) for s in self.shape]
        return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


@dataclass(frozen=True)
class Map(_Field):
    """A map; ``counts``: of str → int."""

    counts: bool = False

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> dict[str, Any]:
        x = msg.get(self.name)
        if self.counts:
            if not isinstance(x, dict) or not all(
                    isinstance(k, str) and is_int(v) for k, v in x.items()):
                raise WireError(f"field {self.name!r} is not a map str -> int", "field")
        elif not isinstance(x, dict):
            raise WireError(f"field {self.name!r} is {type(x).__name__}, expected map", "field")
        return x

    def type_text(self) -> str:
        return "map str → int" if self.counts else "map"


@dataclass(frozen=True)
class Flag(_Field):
    """A bool; an optional one defaults to False (written into the message)."""

    TYPE = "bool"

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> bool:
        x = msg.setdefault(self.name, False) if self.optional else msg.get(self.name)
        if not isinstance(x, bool):
            raise WireError(f"field {self.name!r} is not a bool", "field")
        return x


@dataclass(frozen=True)
class StrList(_Field):
    """A list of str whose length is the size ``bind``; ``what`` prefixes the failure."""

    TYPE = "list of str"

    bind: str = ""
    what: str = "field"

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> list[str]:
        x = msg.get(self.name)
        if isinstance(x, list) and all(isinstance(s, str) for s in x):
            ctx[self.bind] = len(x)
            return x
        raise WireError(f"{self.what} {self.name!r} is not a list of str", "field")

    def shape_text(self) -> str:
        return f"({self.bind},)"


@dataclass(frozen=True)
class IdStr(_Field):
    """A node id string (one key chunk: 1–64 of ``[A-Za-z0-9_.-]``); ``what`` prefixes the failure."""

    TYPE = "str, 1–64 of `[A-Za-z0-9_.-]`"

    what: str = "field"

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> str:
        x = msg.get(self.name)
        if not isinstance(x, str) or not KEY_CHUNK.fullmatch(x):
            raise WireError(f"{self.what} {self.name!r} is not an id string", "field")
        return x


@dataclass(frozen=True)
class Records(_Field):
    """A non-empty list of maps of exactly ``keys``, each checked by ``fields`` with ctx ``"#"``
    its index; its length is the size ``bind``."""

    TYPE = "list of map"

    keys: tuple[str, ...] = ()
    fields: tuple[Any, ...] = ()
    bind: str = "L"

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> list[dict[str, Any]]:
        x = msg.get(self.name)
        keys = set(self.keys)
        if not isinstance(x, list) or not x or not all(
                type(e) is dict and set(e) == keys for e in x):
            raise WireError(f"field {self.name!r} is not a non-empty list of maps of "
                            f"{', '.join(self.keys)}", "field")
        for i, e in enumerate(x):
            ctx["#"] = i
            for f in self.fields:
                f.check(e, ctx)
        ctx[self.bind] = len(x)
        return x

    def shape_text(self) -> str:
        return f"({self.bind},)"

    def rows(self) -> Iterator[Row]:
        yield from super().rows()
        for f in self.fields:
            for name, kind, shape, doc in f.rows():
                yield f"`{self.name}[].{name.strip('`')}`", kind.replace("= #", "= its index"), \
                    shape, doc


@dataclass(frozen=True)
class _Described(_Field):
    """A field whose doc type and shape are given as text: ``kind`` and ``size``."""

    kind: str = ""
    size: str = ""

    def type_text(self) -> str:
        return self.kind

    def shape_text(self) -> str:
        return self.size


@dataclass(frozen=True)
class Custom(_Described):
    """A field with a checker of its own, ``checker(value, ctx) → bound value``, binding
    ``bind``."""

    checker: Callable[[Any, Ctx], Any] | None = None
    bind: str = ""

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> Any:
        ctx[self.bind] = self.checker(msg.get(self.name), ctx)


@dataclass(frozen=True)
class Doc(_Described):
    """A field that is documented and never checked (receivers ignore it like any extra field)."""

    def _check(self, msg: dict[str, Any], ctx: Ctx) -> None:
        """Nothing to check."""


@dataclass(frozen=True)
class Rule:
    """A check across fields: ``fn(msg, ctx)`` raises WireError; its docstring says the rule."""

    fn: Callable[[dict[str, Any], Ctx], None]

    def check(self, msg: dict[str, Any], ctx: Ctx) -> None:
        self.fn(msg, ctx)


@dataclass(frozen=True)
class Group:
    """Checks that apply only when the field ``when`` is present, or — with ``together`` — when
    any of those fields is (then all must be: else ``need_msg``, reason ``field``). ``label``
    heads its doc rows (with ``when``)."""

    checks: tuple[Any, ...]
    when: str | None = None
    together: tuple[str, ...] = ()
    label: str | None = None
    need_msg: str = ""
    compiled_checks: tuple[Check, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "compiled_checks", compiled(self.checks))

    def check(self, msg: dict[str, Any], ctx: Ctx) -> None:
        if self.when is not None:
            if self.when not in msg:
                return
        else:
            has = [k in msg for k in self.together]
            if not any(has):
                return
            if not all(has):
                raise WireError(self.need_msg, "field")
        for check in self.compiled_checks:
            check(msg, ctx)


@dataclass(frozen=True)
class Kind:
    """One message kind: its envelope rules and its body, an ordered tuple of checks.

    ``frame_lo``: the lowest frame id (−1 for out-of-frame kinds); ``frame_fixed``: the only
    frame id allowed, if any. ``cam_lo`` / ``cam_hi``: the payload id's range (``cam_hi`` an int
    or ``"N-1"``, the receiver's last camera id). ``timed``: it carries ``due_ns`` and
    ``budget_ns`` (``head``, checked before the body). ``size(n)``: the largest body in bytes for
    n cameras; ``size_doc`` its formula. ``doc``: what the kind is for.
    """

    name: str
    body: tuple[Any, ...]
    frame_lo: int = 0
    frame_fixed: int | None = None
    cam_lo: int = -1
    cam_hi: int | str = -1
    timed: bool = False
    head: tuple[Any, ...] = ()
    size: Callable[[int], int] = lambda n: 0
    size_doc: str = ""
    doc: str = ""

    #: The functions of the head and body checks, in order (what a validator runs).
    checks: tuple[Check, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.cam_hi, int) and self.cam_hi != "N-1":
            raise ValueError(f"cam_hi is an int or 'N-1', not {self.cam_hi!r}")
        object.__setattr__(self, "checks", compiled(self.head + self.body))

    def rows(self) -> Iterator[tuple[str, Row]]:
        """(kind label, row) of every body field, groups with their own label."""
        yield from _rows(self.name, self.body)


def compiled(checks: Sequence[Any]) -> tuple[Check, ...]:
    """The functions that run ``checks`` in order (a rule's own function; no :class:`Doc`)."""
    return tuple(c.fn if isinstance(c, Rule) else c.check for c in checks if not isinstance(c, Doc))


def _rows(label: str, checks: Sequence[Any]) -> Iterator[tuple[str, Row]]:
    for c in checks:
        if isinstance(c, Group):
            yield from _rows(c.label if c.when is not None and c.label else label, c.checks)
        elif not isinstance(c, Rule):
            for row in c.rows():
                yield label, row
