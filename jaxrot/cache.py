"""Per-scene caches of compiled functions, which do not keep their scene alive.

A `Scene` is static data compared by identity, so it can key the jitted
functions made for it (its step, its scans, its neighbour updates). They live
here, not in the scene: `per_scene(scene, key, make)` keeps what `make()`
returns for as long as the scene exists. The functions it makes must not hold
the scene strongly (the table would then never let it go): `bind(fn, scene)`
is `functools.partial(fn, scene)` with the scene held by a weak reference.
"""

import weakref

_TABLES = weakref.WeakKeyDictionary()  # scene -> {key: value}


def per_scene(scene, key, make):
    """`make()`, made once per (scene, key) and kept while the scene lives."""
    table = _TABLES.setdefault(scene, {})
    if key not in table:
        table[key] = make()
    return table[key]


def bind(fn, scene, **keywords):
    """`functools.partial(fn, scene, **keywords)`, holding the scene weakly."""
    ref = weakref.ref(scene)

    def bound(*args, **kwargs):
        s = ref()
        if s is None:
            raise ReferenceError(
                f"{fn.__name__} was made for a Scene that no longer exists; keep the scene while you use its functions."
            )
        return fn(s, *args, **keywords, **kwargs)

    # not functools.wraps: its __wrapped__ would give jit the signature with the scene in it
    bound.__name__, bound.__qualname__, bound.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
    return bound


class SceneRef:
    """A hashable handle on a scene, by identity, that holds it weakly: what goes where JAX
    keeps it in its global caches (a `custom_jvp`'s static arguments, a primitive's
    parameters), so that they never keep the scene alive. Call it for the scene."""

    __slots__ = ("_ref", "_id", "__weakref__")

    def __init__(self, scene):
        self._ref, self._id = weakref.ref(scene), id(scene)

    def __call__(self):
        scene = self._ref()
        if scene is None:
            raise ReferenceError("a function made for a Scene that no longer exists was called; keep the scene "
                                 "while you use its functions.")
        return scene

    def __hash__(self):
        return self._id

    def __eq__(self, other):
        return isinstance(other, SceneRef) and self._ref() is not None and self._ref() is other._ref()


def scene_ref(scene):
    """The scene's one `SceneRef` (the same handle each call, so JAX's caches hit)."""
    return per_scene(scene, "scene_ref", lambda: SceneRef(scene))
