"""Find dynamics plugins by name.

Forms accepted by :func:`lookup` (and by a spec's ``dynamics`` line):

* a built-in name (``unicycle``, ``quadrotor``, ``double_integrator``, ``pendulum``);
* ``package.module:ClassName`` (imported);
* ``path/to/file.py:ClassName`` (loaded from the file; relative paths resolve against
  ``base_dir``, the spec file's folder, then the working directory);
* a name registered by an installed package in the entry-point group ``stlsynth.dynamics``
  (read lazily; never shadows a built-in).

The first and last forms are *installed* plugins; the two ``:`` forms import code named by
the text. :func:`lookup` and :func:`make` take ``allow_code``: with ``allow_code=False``
(how a model file's stored spec is loaded) only installed plugins load, and anything else
raises :class:`UntrustedPluginError` before a file is read or a module imported.

Importing this module imports no plugin and no torch.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import re
import sys
from functools import lru_cache
from pathlib import Path

from stlsynth.dynamics.base import Dynamics, ParamInfo
from stlsynth.errors import UsageError, did_you_mean

ENTRY_POINT_GROUP = "stlsynth.dynamics"
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

_BUILTINS: dict[str, str] = {
    "unicycle": "stlsynth.dynamics.unicycle:Unicycle",
    "quadrotor": "stlsynth.dynamics.quadrotor:Quadrotor",
    "double_integrator": "stlsynth.dynamics.double_integrator:DoubleIntegrator",
    "pendulum": "stlsynth.dynamics.pendulum:Pendulum",
}


class UntrustedPluginError(UsageError):
    """A dynamics name that would import code nobody vouched for (``allow_code=False``)."""

    def __init__(self, message: str, name: str):
        super().__init__(message)
        self.name = name


def register(name: str, entry_point: str) -> None:
    """Register a built-in-style name for ``module:ClassName`` (imported on first lookup)."""
    _BUILTINS[name] = entry_point
    lookup.cache_clear()


def _plugin_entry_points() -> dict[str, str]:
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
            if ep.name not in _BUILTINS}


def available() -> dict[str, str]:
    """Name -> ``module:ClassName`` of every built-in and entry-point plugin."""
    return {**_BUILTINS, **_plugin_entry_points()}


def is_installed(name: str) -> bool:
    """Whether ``name`` is a built-in or registered name, an installed entry point, or the
    ``module:ClassName`` target of one of those (nothing else is imported by
    ``allow_code=False``)."""
    names = available()
    return name in names or name in names.values()


def check_allowed(name: str, allow_code: bool) -> None:
    """:class:`UntrustedPluginError` if ``name`` would import code and ``allow_code`` is
    False (see the module docstring)."""
    if allow_code or is_installed(name):
        return
    kind = "file" if (":" in name and (name.rsplit(":", 1)[0].endswith(".py")
                                       or "/" in name or "\\" in name)) else "module"
    raise UntrustedPluginError(
        f'dynamics "{name}" names a Python {kind}, not a built-in or installed plugin, and '
        "was not imported: loading it would run its code. Name the plugin yourself "
        "(dynamics=...) or allow the code (trust_plugins=True) if you trust it.", name)


def _load_file(path: Path, attr: str, spec_text: str) -> object:
    mod_name = f"stlsynth_user_dynamics_{abs(hash(str(path.resolve())))}"
    if mod_name in sys.modules:
        module = sys.modules[mod_name]
    else:
        spec = importlib.util.spec_from_file_location(mod_name, path)
        if spec is None or spec.loader is None:
            raise UsageError(f'Cannot load dynamics file "{path}" (from "{spec_text}"). '
                             "Give a Python file as path/to/file.py:ClassName.")
        module = importlib.util.module_from_spec(spec)
        sys.modules[mod_name] = module
        try:
            spec.loader.exec_module(module)
        except (Exception, SystemExit) as exc:  # SystemExit too: a plugin cannot end stlsynth
            del sys.modules[mod_name]
            raise UsageError(f'Importing dynamics file "{path}" failed: '
                             f"{type(exc).__name__}: {exc}. Fix the file and try again.") from exc
    return _get_attr(module, attr, spec_text)


def _get_attr(module: object, attr: str, spec_text: str) -> object:
    try:
        return getattr(module, attr)
    except AttributeError:
        names = [n for n in dir(module) if not n.startswith("_")]
        raise UsageError(f'"{spec_text}": the module has no attribute "{attr}".'
                         f"{did_you_mean(attr, names)} Name a Dynamics subclass defined there."
                         ) from None


def _load_target(target: str, spec_text: str, base_dir: Path | None) -> object:
    if ":" not in target:
        raise UsageError(f'Bad dynamics target "{target}": use module:ClassName.')
    where, attr = target.rsplit(":", 1)
    if where.endswith(".py") or "/" in where or "\\" in where:
        candidates = [Path(where)]
        if base_dir is not None and not Path(where).is_absolute():
            candidates.insert(0, base_dir / where)
        for path in candidates:
            if path.is_file():
                return _load_file(path, attr, spec_text)
        raise UsageError(f'Dynamics file "{where}" not found (from "{spec_text}"). '
                         "Give the path relative to the spec file or the working directory.")
    try:
        module = importlib.import_module(where)
    except ImportError as exc:
        raise UsageError(f'Cannot import module "{where}" for dynamics "{spec_text}": {exc}. '
                         "Check the module is installed or on PYTHONPATH.") from None
    except (Exception, SystemExit) as exc:  # the module's own code failed on import
        raise UsageError(f'Importing module "{where}" for dynamics "{spec_text}" failed: '
                         f"{type(exc).__name__}: {exc}. Fix the module and try again.") from exc
    return _get_attr(module, attr, spec_text)


@lru_cache(maxsize=64)
def _lookup_cached(name: str, base_dir: str | None) -> type[Dynamics]:
    base = Path(base_dir) if base_dir else None
    if name in _BUILTINS:
        obj = _load_target(_BUILTINS[name], name, base)
    elif ":" in name:
        obj = _load_target(name, name, base)
    else:
        plugins = _plugin_entry_points()
        if name not in plugins:
            names = sorted(available())
            raise UsageError(f'Unknown dynamics "{name}".{did_you_mean(name, names)} '
                             f"Available: {', '.join(names)}; or give package.module:ClassName "
                             "or path/to/file.py:ClassName.")
        obj = _load_target(plugins[name], name, base)
    if not (isinstance(obj, type) and issubclass(obj, Dynamics)):
        raise UsageError(f'"{name}" is not a stlsynth Dynamics subclass. Subclass '
                         "stlsynth.dynamics.base.Dynamics and define state_names, "
                         "control_names, params, bound and step.")
    if not obj.state_names or not obj.control_names:
        raise UsageError(f'Dynamics "{name}" declares no state_names or no control_names. '
                         "Set both class attributes.")
    fault = _class_fault(obj)
    if fault:
        raise UsageError(f'Dynamics "{name}": {fault}.')
    return obj


def _names_fault(what: str, names: object) -> str | None:
    if isinstance(names, str) or not isinstance(names, tuple | list):
        return f'{what} must be a tuple of names such as ("x", "y"), not {names!r}'
    bad = [n for n in names if not isinstance(n, str) or not _IDENT.fullmatch(n)]
    if bad:
        return (f"{what} must be names of ASCII letters, digits and _ (not starting with a "
                f"digit); {bad[0]!r} is not")
    dupes = sorted({n for n in names if list(names).count(n) > 1})
    if dupes:
        return f"{what} repeats {', '.join(dupes)}; each name must be unique"
    return None


def _class_fault(cls: type[Dynamics]) -> str | None:
    """What is wrong with a plugin class's attributes (None if nothing)."""
    import math

    for what, names in (("state_names", cls.state_names), ("control_names", cls.control_names),
                        ("params", tuple(cls.params))):
        fault = _names_fault(what, names)
        if fault:
            return fault
    for pname, info in cls.params.items():
        if not isinstance(info, ParamInfo):
            return f'params["{pname}"] must be a ParamInfo(default, lo, hi), not {info!r}'
        values = (info.lo, info.default, info.hi)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values) \
                or not info.lo <= info.default <= info.hi:
            return (f'params["{pname}"] needs finite numbers lo <= default <= hi, got lo '
                    f"{info.lo!r}, default {info.default!r}, hi {info.hi!r}")
    unknown = [s for s in cls.position_states if s not in cls.state_names]
    if unknown:
        return (f"position_states names {', '.join(map(str, unknown))}, which "
                f"{'is' if len(unknown) == 1 else 'are'} not in state_names "
                f"({', '.join(cls.state_names)})")
    groups = cls.position_groups
    if groups:
        if not isinstance(groups, tuple | list) or not all(
                isinstance(g, tuple | list) for g in groups):
            return (f"position_groups must be a tuple of tuples of position states, e.g. "
                    f'(("x1", "y1"), ("x2", "y2")), not {groups!r}')
        sizes = {len(g) for g in groups}
        if len(sizes) != 1 or sizes.pop() not in (2, 3):
            return ("position_groups must all have the same length, 2 or 3 (one position "
                    f"per drawn axis); got {[list(g) for g in groups]}")
        unknown = [s for g in groups for s in g if s not in cls.state_names]
        if unknown:
            return (f"position_groups names {', '.join(map(str, unknown))}, not in "
                    f"state_names ({', '.join(cls.state_names)})")
    hidden = cls.default_hidden
    if not isinstance(hidden, tuple | list) or not all(
            isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden):
        return f"default_hidden must be a tuple of positive layer sizes, not {hidden!r}"
    return None


def lookup(name: str, base_dir: str | Path | None = None, *,
           allow_code: bool = True) -> type[Dynamics]:
    """The plugin class for ``name`` (see module docstring); :class:`UsageError` if unknown,
    :class:`UntrustedPluginError` if it would import code and ``allow_code`` is False."""
    check_allowed(name, allow_code)
    return _lookup_cached(name, str(base_dir) if base_dir is not None else None)


lookup.cache_clear = _lookup_cached.cache_clear  # type: ignore[attr-defined]


def make(name: str, base_dir: str | Path | None = None, *, allow_code: bool = True) -> Dynamics:
    """An instance of the plugin named ``name`` (a failing constructor is a UsageError;
    ``allow_code`` as in :func:`lookup`)."""
    cls = lookup(name, base_dir, allow_code=allow_code)
    try:
        return cls()
    except Exception as exc:  # noqa: BLE001 - user code: any failure is the plugin's
        raise UsageError(f'Dynamics plugin "{name}" failed in its constructor: '
                         f"{type(exc).__name__}: {exc}. A plugin class must be constructible "
                         "with no arguments; fix it (stlsynth --debug shows the traceback)."
                         ) from exc


def describe_all(base_dir: str | Path | None = None) -> list[dict]:
    """:meth:`Dynamics.describe` of every available plugin (sorted by name), each with its
    ``target``; a plugin that cannot be loaded gets an ``error`` entry instead."""
    out = []
    for name, target in sorted(available().items()):
        try:
            info = lookup(name, base_dir).describe()
            info["name"] = name
        except UsageError as exc:
            info = {"name": name, "error": exc.message}
        info["target"] = target
        out.append(info)
    return out

