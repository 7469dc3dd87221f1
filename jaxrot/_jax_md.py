"""jax-md's neighbour-list types (`partition`, `dataclasses`), without the import-time work of its package.

`import jax_md` runs the package's `__init__`, which imports every submodule: `jax_md.rigid_body`
computes its shapes eagerly (about 120 small XLA compilations) and `jax_md.energy` pulls in e3nn
and scipy.signal -- 6-9 s on a 2-core machine, paid by every `import jaxrot`, every CLI run and
every notebook kernel. jaxrot needs `partition` and what it imports (space, util, dataclasses).

So when `jax_md` is not imported yet, the package is registered without running its `__init__`,
and its other submodules load on first access: `import jax_md; jax_md.energy` and
`from jax_md import energy` work as before. A name that is not a submodule runs the package's
`__init__` then, once, and is looked up in what it defined.
"""

import importlib
import importlib.util
import pkgutil
import sys


def _lazy_package():
    spec = importlib.util.find_spec("jax_md")
    if spec is None:
        raise ImportError("jaxrot needs jax-md: pip install jax-md")
    package = importlib.util.module_from_spec(spec)  # the package module, with its __path__; __init__ not run

    ran = []  # whether the package's own __init__ has run

    def __getattr__(name):
        if "." not in name:
            try:
                return importlib.import_module(f"jax_md.{name}")
            except ModuleNotFoundError as e:
                if e.name != f"jax_md.{name}":  # a submodule's own missing dependency: say so
                    raise
            if not ran:  # not a submodule: a name of the package's __init__, which runs now, once
                ran.append(True)
                spec.loader.exec_module(package)
                if name in package.__dict__:
                    return package.__dict__[name]
        raise AttributeError(f"module 'jax_md' has no attribute {name!r}")

    def __dir__():
        return sorted(set(package.__dict__) | {m.name for m in pkgutil.iter_modules(package.__path__)})

    package.__getattr__, package.__dir__ = __getattr__, __dir__
    sys.modules["jax_md"] = package


if "jax_md" not in sys.modules:
    _lazy_package()

from jax_md import dataclasses, partition  # noqa: E402

__all__ = ["dataclasses", "partition"]
