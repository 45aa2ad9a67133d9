"""The public API is annotated and documents its parameters (numpydoc).

The rule, for every public function and method of the public API:

- every parameter (bar ``self``/``cls`` and ``*args``/``**kwargs``) has an annotation, and so
  does the return value (``__init__`` excepted); a property's getter has a return annotation;
- with two or more parameters (bar ``self``/``cls``), the docstring has a numpydoc
  ``Parameters`` section that names every parameter (bar those starting with ``_``; one entry
  may name several, ``a, b : float``; ``Other Parameters`` counts too). An ``__init__`` is
  covered by its class's ``Parameters`` section (as numpydoc documents a constructor, and
  mkdocstrings' ``merge_init_into_class`` shows it); an ``__init__`` that :mod:`dataclasses`
  generates is covered by the class's ``Attributes`` section (the fields are the parameters).

"Public" means: the functions and classes defined in a public module (no part of its dotted
name starts with ``_``; ``lmdp`` itself included) and named by its ``__all__`` (or, without
``__all__``, not starting with ``_``), plus what a public module's ``__all__`` re-exports from a
private one (``lmdp.Progress`` from ``lmdp._callbacks``, ``lmdp.basis.Exact`` from
``lmdp._presolve``); of a class, its methods, classmethods and staticmethods not starting with
``_``, and its ``__init__``.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import pkgutil
from collections.abc import Callable, Iterator

import lmdp

# To be annotated: the public functions of the modules another developer is editing now
# (solve, hierarchy, multitask, basis, _validate, _logspace, _callbacks, _positive, _absorbing),
# which do not follow the rule yet. Remove an entry once its function does (the test
# ``test_allow_list_has_no_stale_entries`` fails on an entry that passes, so this only shrinks);
# the list is to end empty.
TO_BE_ANNOTATED = frozenset({
    # every public function follows the rule now
})

#: The numpydoc sections whose entries can document a function's parameters.
PARAMETER_SECTIONS = ("Parameters", "Other Parameters")


def _private(dotted: str) -> bool:
    return any(part.startswith("_") for part in dotted.split(".")[1:])


def _public_modules() -> Iterator[object]:
    yield lmdp
    for info in pkgutil.walk_packages(lmdp.__path__, "lmdp."):
        if _private(info.name):
            continue
        try:
            yield importlib.import_module(info.name)
        except ModuleNotFoundError as exc:  # an optional dependency (gymnasium, dask) is missing
            if (exc.name or "").split(".")[0] == "lmdp":
                raise


def _public_api() -> Iterator[tuple[str, Callable, type | None]]:
    """``(name, function, class or None)`` for every public function and method, once each."""
    seen: set[int] = set()
    for module in _public_modules():
        exported = getattr(module, "__all__", None)
        names = exported if exported is not None else [n for n in dir(module) if not n.startswith("_")]
        for name in names:
            obj = getattr(module, name, None)
            home = getattr(obj, "__module__", None) or ""
            defined_here = home == module.__name__
            reexported = exported is not None and home.startswith("lmdp.") and _private(home)
            if not (defined_here or reexported) or id(obj) in seen:
                continue
            seen.add(id(obj))
            if inspect.isfunction(obj):
                yield f"{home}.{obj.__qualname__}", obj, None
            elif inspect.isclass(obj):
                for attr, member in vars(obj).items():
                    if attr.startswith("_") and attr != "__init__":
                        continue
                    if isinstance(member, property):
                        member = member.fget
                    elif isinstance(member, functools.cached_property):
                        member = member.func
                    func = member.__func__ if isinstance(member, (classmethod, staticmethod)) else member
                    if inspect.isfunction(func):
                        yield f"{home}.{obj.__qualname__}.{attr}", func, obj


def _sections(doc: str) -> dict[str, list[str]]:
    """The numpydoc sections of ``doc`` (dedented): title -> the lines under its dashes."""
    lines = doc.splitlines()
    heads = [
        i for i in range(len(lines) - 1)
        if lines[i].strip() and not lines[i][0].isspace()
        and set(lines[i + 1].strip()) == {"-"} and len(lines[i + 1].strip()) >= 3
    ]
    return {
        lines[i].strip(): lines[i + 2:end]
        for i, end in zip(heads, [*heads[1:], len(lines) + 1])
    }


def _entries(lines: list[str]) -> set[str]:
    """The names that the entries of a section document (``a, b : float`` -> a, b)."""
    out = set()
    for line in lines:
        if line.strip() and not line[0].isspace():
            out.update(name.strip().lstrip("*") for name in line.split(" : ")[0].split(","))
    return out


def _generated_init(cls: type, func: Callable) -> bool:
    """Whether ``func`` is the ``__init__`` that :mod:`dataclasses` wrote for ``cls``."""
    return dataclasses.is_dataclass(cls) and func.__code__.co_filename == "<string>"


def _problems(name: str, func: Callable, cls: type | None) -> list[str]:
    sig = inspect.signature(func)
    params = [p for p in sig.parameters.values() if p.name not in ("self", "cls")]
    out = []
    unannotated = [
        p.name for p in params
        if p.annotation is p.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    ]
    if unannotated:
        out.append(f"parameters without annotations: {', '.join(unannotated)}")
    if sig.return_annotation is sig.empty and func.__name__ != "__init__":
        out.append("no return annotation")
    if len(params) < 2:
        return out
    titles = PARAMETER_SECTIONS
    sections = _sections(inspect.getdoc(func) or "")
    what, doc = "'Parameters' section", "the docstring"
    if cls is not None and func.__name__ == "__init__":
        doc = "the class docstring"
        class_sections = _sections(inspect.getdoc(cls) or "")
        if _generated_init(cls, func):
            titles = (*titles, "Attributes")
            what = "'Attributes' (or 'Parameters') section"
        sections = {title: sections.get(title, []) + class_sections.get(title, [])
                    for title in {*sections, *class_sections}}
    if not any(title in sections for title in titles):
        out.append(f"{len(params)} parameters but no {what} in {doc}")
        return out
    documented = set().union(*(_entries(sections.get(title, [])) for title in titles))
    undocumented = [p.name for p in params if p.name not in documented and not p.name.startswith("_")]
    if undocumented:
        out.append(f"missing from the {what} of {doc}: {', '.join(undocumented)}")
    return out


def _report() -> dict[str, list[str]]:
    return {name: found for name, func, cls in _public_api() if (found := _problems(name, func, cls))}


def test_public_functions_are_annotated_and_documented() -> None:
    report = _report()
    failing = {name: found for name, found in report.items() if name not in TO_BE_ANNOTATED}
    assert not failing, "public functions breaking the rule (see this module's docstring):\n" + "\n".join(
        f"  {name}: {'; '.join(found)}" for name, found in sorted(failing.items())
    )


def test_allow_list_has_no_stale_entries() -> None:
    names = {name for name, _, _ in _public_api()}
    report = _report()
    stale = sorted(name for name in TO_BE_ANNOTATED if name not in report)
    assert not stale, "follow the rule now (or are gone): remove from TO_BE_ANNOTATED:\n" + "\n".join(
        f"  {name}{'' if name in names else ' (not a public function)'}" for name in stale
    )


def test_the_check_sees_the_api() -> None:
    """The walk finds what it is meant to (a guard against a check that passes on nothing)."""
    names = {name for name, _, _ in _public_api()}
    for expected in (
        "lmdp.model.LMDP.__init__",  # a class's constructor
        "lmdp.policy.controlled_policy",  # a function
        "lmdp._callbacks.Progress.__init__",  # re-exported by lmdp from a private module
        "lmdp._presolve.exact.Exact.__init__",  # re-exported by lmdp.basis, and a dataclass
    ):
        assert expected in names
    assert len(names) > 150


def test_the_rule_on_examples() -> None:
    """What the rule accepts and refuses, on small stand-ins."""

    def bare(a, b):
        """Two parameters, neither annotated nor documented."""

    def documented(a: int, *rest: int, b: float = 0.0) -> None:
        """Documented.

        Parameters
        ----------
        a, *rest : int
            Numbers.

        Other Parameters
        ----------------
        b : float
            A number.
        """

    def partly(a: int, b: int, _private: int = 0) -> None:
        """Partly documented.

        Parameters
        ----------
        a : int
            A number.
        """

    class Documented:
        """A class.

        Parameters
        ----------
        x, y : float
            Coordinates.
        """

        def __init__(self, x: float, y: float):
            pass

    @dataclasses.dataclass
    class Record:
        """A record.

        Attributes
        ----------
        x : float
        y : float
        """

        x: float
        y: float

    @dataclasses.dataclass
    class Undocumented:
        """A record without sections."""

        x: float
        y: float

    assert _problems("bare", bare, None) == [
        "parameters without annotations: a, b",
        "no return annotation",
        "2 parameters but no 'Parameters' section in the docstring",
    ]
    assert _problems("documented", documented, None) == []
    assert _problems("partly", partly, None) == ["missing from the 'Parameters' section of the docstring: b"]
    assert _problems("Documented.__init__", Documented.__init__, Documented) == []
    assert _problems("Record.__init__", Record.__init__, Record) == []
    assert _problems("Undocumented.__init__", Undocumented.__init__, Undocumented) == [
        "2 parameters but no 'Attributes' (or 'Parameters') section in the class docstring"
    ]
