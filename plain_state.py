"""An object's state as plain data, and that data grafted back onto a twin built from the same settings.

An optimizer's state (ours, and pycma's inside CMAES) is its attributes all the way down: numbers,
arrays, lists, dicts, ranges and the numpy Generators it draws from. `capture` walks them into a tree
of plain values; `graft` walks the same tree into a twin, an object of the same class built from the
run's own settings, setting each value where the tree says.

The tree never names a class, a function or a module, and holds no strings of the object's: every
object, type, callable and option string comes from the twin. So a tree read from a file can change
numbers, never code, and the twin's options stay the settings' own. Nodes:

    None, bool, int, float          themselves
    numpy array                     a copy (numeric dtypes only); a numpy scalar is {"scalar": 0-d array}
    list                            [node, ...]
    {"tuple": [node, ...]}          {"range": [start, stop, step]}
    {"dict": [[key, node], ...]}    keys are leaves or tuples of them
    {"object": {name: node}}        an instance's attributes; its class is the twin's
    {"generator": {...}}            a numpy Generator's bit-generator state (ints and its name)
    {"alias": k}                    the k-th array or container met so far (shared references stay shared)
    {"kept": None}                  what the twin keeps: its callables, strings, and what `exclude` names
"""

import types

import numpy as np

# Arrays whose values are numbers, stored as they are: booleans, integers and floats.
ARRAY_KINDS = frozenset("biuf")
LEAF_TYPES = (type(None), bool, int, float)
# The twin's own, never taken from a tree: text (paths, option strings pycma evaluates) and modules; so are
# functions, classes and C's callables (numpy's functions), which _Capture keeps as it meets them.
KEPT_TYPES = (str, bytes, types.ModuleType)
CONTAINER_TYPES = (tuple, list, dict, np.ndarray, np.random.Generator)
_HEAP_TYPE = 1 << 9  # Py_TPFLAGS_HEAPTYPE: a class defined in Python, not one of C's
KEPT = {"kept": None}
ITEMS = "[items]"  # the items of a list or dict of a class of its own, beside its attributes (never an attribute name)


class StateMismatch(ValueError):
    """A tree that does not fit its twin (another optimizer, another network, or not a state at all)."""


def capture(obj, exclude=()):
    """The plain tree of `obj`'s state; objects in `exclude` (and whatever only they hold) stay the twin's."""
    return _Capture({id(item) for item in exclude}).node(obj)


def graft(twin, tree, exclude=()):
    """Set `twin`'s state to `tree` (from `capture` of an object of its class, built alike), in place.

    StateMismatch if the tree holds an object where the twin has none, or is not a tree."""
    grafted = _Graft({id(item) for item in exclude}).node(twin, tree)
    if grafted is not twin:
        raise StateMismatch("the state is not an object's")


class _Capture:
    def __init__(self, excluded):
        self.excluded = excluded
        self.seen = {}  # id -> ordinal of every array and container met, in walk order
        self.keep_alive = []  # so no id is reused while walking

    def shared(self, value):
        """{"alias": k} if `value` was met before; else it is numbered and None."""
        ordinal = self.seen.get(id(value))
        if ordinal is not None:
            return {"alias": ordinal}
        self.seen[id(value)] = len(self.seen)
        self.keep_alive.append(value)
        return None

    def node(self, value):
        if isinstance(value, LEAF_TYPES) and not isinstance(value, np.generic):
            return value
        if id(value) in self.excluded or isinstance(value, KEPT_TYPES):
            return KEPT
        if isinstance(value, np.generic):
            return {"scalar": self.array(np.asarray(value))}
        if isinstance(value, range):
            return {"range": [value.start, value.stop, value.step]}
        if not isinstance(value, CONTAINER_TYPES) and not _is_instance_of_python_class(value):
            if callable(value):  # a function, a class, or a callable of C's such as numpy's functions
                return KEPT
            raise TypeError("cannot capture a %s.%s as plain data" % (type(value).__module__, type(value).__name__))
        if isinstance(value, tuple):  # immutable, so never numbered: sharing one changes nothing
            return {"tuple": [self.node(item) for item in value]}
        alias = self.shared(value)  # numbered before its contents, as _Graft numbers them
        if alias is not None:
            return alias
        if isinstance(value, np.ndarray):
            return self.array(value)
        if isinstance(value, np.random.Generator):
            return {"generator": value.bit_generator.state}
        if isinstance(value, list):
            items = [self.node(item) for item in value]
            return items if type(value) is list else {"object": {ITEMS: items, **self.attributes(value)}}
        if isinstance(value, dict):
            pairs = [[self.key(key), self.node(item)] for key, item in value.items()]
            return {"dict": pairs} if type(value) is dict else {"object": {ITEMS: pairs, **self.attributes(value)}}
        return {"object": self.attributes(value)}

    def attributes(self, value):
        return {name: self.node(item) for name, item in vars(value).items()} if hasattr(value, "__dict__") else {}

    def key(self, key):
        if isinstance(key, tuple):
            return {"tuple": [self.key(item) for item in key]}
        if isinstance(key, LEAF_TYPES) or isinstance(key, str):
            return key
        if isinstance(key, np.generic):
            return key.item()
        raise TypeError("cannot capture a dict key %r as plain data" % (key,))

    @staticmethod
    def array(value):
        if value.dtype.kind not in ARRAY_KINDS:
            raise TypeError("cannot capture an array of %s as plain data" % value.dtype)
        return np.array(value, copy=True)


class _Graft:
    def __init__(self, excluded):
        self.excluded = excluded
        self.met = []  # what each ordinal of the tree became, in walk order

    def number(self, value):
        self.met.append(value)
        return value

    def node(self, twin, tree):  # noqa: C901  (one case per kind of node, as the module's table lists them)
        if twin is not None and id(twin) in self.excluded and not _is_kept(tree):
            raise StateMismatch("the state sets a part of the optimizer that its settings make")
        if isinstance(tree, LEAF_TYPES):
            return tree
        if isinstance(tree, np.ndarray):
            return self.number(self.array(tree))
        if isinstance(tree, list):
            made = self.number([])
            made.extend(self.items(twin if type(twin) is list else None, tree))
            return made
        if not (isinstance(tree, dict) and len(tree) == 1):
            raise StateMismatch("a state node is neither data nor a tagged value")
        (kind, body), = tree.items()
        if kind == "kept":
            return twin
        if kind == "scalar" and isinstance(body, np.ndarray) and body.ndim == 0:
            return self.array(body)[()]
        if kind == "range" and isinstance(body, list) and len(body) == 3 and all(_is_int(item) for item in body):
            return range(*body)
        if kind == "alias" and _is_int(body) and 0 <= body < len(self.met):
            return self.met[body]
        if kind == "generator" and isinstance(body, dict):
            return self.generator(twin, body)
        if kind == "tuple" and isinstance(body, list):
            return tuple(self.node(_item(twin, index, tuple), item) for index, item in enumerate(body))
        if kind == "dict" and isinstance(body, list):
            made = self.number({})
            made.update(self.pairs(twin if type(twin) is dict else None, body))
            return made
        if kind == "object" and isinstance(body, dict):
            return self.instance(twin, body)
        raise StateMismatch("a state node of kind %r is malformed" % kind)

    def items(self, twin, tree):
        return [self.node(_item(twin, index, list), item) for index, item in enumerate(tree)]

    def pairs(self, twin, pairs):
        grafted = []
        for pair in pairs:
            if not (isinstance(pair, list) and len(pair) == 2):
                raise StateMismatch("a dict's state is not a list of pairs")
            key = self.key(pair[0])
            grafted.append((key, self.node(twin.get(key) if twin is not None else None, pair[1])))
        return grafted

    def key(self, key):
        if isinstance(key, dict) and set(key) == {"tuple"} and isinstance(key["tuple"], list):
            return tuple(self.key(item) for item in key["tuple"])
        if isinstance(key, LEAF_TYPES) or isinstance(key, str):
            return key
        raise StateMismatch("a dict key in the state is not plain data")

    def instance(self, twin, attributes):
        """The twin's own object, its attributes (and items, for a list or dict of a class of its own) set."""
        if twin is None or isinstance(twin, LEAF_TYPES + KEPT_TYPES) or not _is_instance_of_python_class(twin):
            raise StateMismatch("the state holds an object where this optimizer has %s" % (
                "none" if twin is None else "a %s" % type(twin).__name__))
        self.number(twin)
        attributes = dict(attributes)
        if isinstance(twin, list) and ITEMS in attributes:
            twin[:] = self.items(twin, attributes.pop(ITEMS))
        elif isinstance(twin, dict) and ITEMS in attributes:
            items = self.pairs(twin, attributes.pop(ITEMS))
            twin.clear()
            twin.update(items)
        state = vars(twin)
        for name, tree in attributes.items():
            # An attribute of the class (a method, a property) is never shadowed by the state's.
            if not name.isidentifier() or name.startswith("__") or (name not in state and hasattr(type(twin), name)):
                raise StateMismatch("the state sets %r, which no state of a %s has" % (name, type(twin).__name__))
            grafted = self.node(state.get(name), tree)
            if name in state or not _is_kept(tree):
                state[name] = grafted  # through the instance's dict: no property or __setattr__ runs
        return twin

    def generator(self, twin, state):
        if not isinstance(twin, np.random.Generator) or state.get("bit_generator") != type(twin.bit_generator).__name__:
            raise StateMismatch("the state holds a random generator this optimizer does not have")
        try:
            twin.bit_generator.state = state
        except (TypeError, ValueError, KeyError, OverflowError):
            raise StateMismatch("the state's random generator state is malformed") from None
        return self.number(twin)

    @staticmethod
    def array(tree):
        if tree.dtype.kind not in ARRAY_KINDS:
            raise StateMismatch("the state holds an array of %s" % tree.dtype)
        return np.array(tree, copy=True)


def _item(container, index, kind):
    return container[index] if isinstance(container, kind) and index < len(container) else None


def _is_instance_of_python_class(value):
    """An instance of a class written in Python (ours, pycma's), whose attributes are its state; not a
    function, a class, or an object of C's."""
    kind = type(value)
    return bool(kind.__flags__ & _HEAP_TYPE) and not isinstance(value, (type, types.FunctionType, types.MethodType)) \
        and hasattr(value, "__dict__")


def _is_kept(tree):
    return isinstance(tree, dict) and "kept" in tree


def _is_int(value):
    return isinstance(value, int) and not isinstance(value, bool)
