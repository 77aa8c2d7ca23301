"""Hostile pickles for the LeRobot decoder: each must be refused, run nothing, crash nothing.

:func:`crafted` are written by hand: code-execution reducers of every kind aimed at a canary
file (``os.system``, ``subprocess``, ``builtins.eval``/``exec``/``open``, nested loads through
``pickle.loads`` and ``torch.storage._load_from_bytes``, torch's tensor rebuild, …), abuse of
the allowed numpy reconstructors (object dtypes, structured dtypes, wrong sizes, huge shapes),
inert-class abuse (unknown fields, ``__class__``, call arguments), and opcodes the allow-list
must refuse (persistent ids, extension codes, ``INST``/``OBJ``) or survive (deep nesting,
truncation, huge lengths). :func:`mutated` flips, inserts and cuts bytes of a valid payload and
splices hostile globals into it. :func:`corpus` is both, ``count`` in all, reproducibly.
"""

from __future__ import annotations

import pickle
import random
import struct
from collections.abc import Iterator
from pathlib import Path

HELPERS = "lerobot.async_inference.helpers"


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _text(value: str) -> bytes:
    raw = value.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def _call(module: str, name: str, *args: str) -> bytes:
    """``module.name(*args)`` as a protocol-2 pickle."""
    return b"\x80\x02" + _global(module, name) + b"(" + b"".join(map(_text, args)) + b"tR."


def _stack_call(module: str, name: str, *args: str) -> bytes:
    """The same call through protocol 4's STACK_GLOBAL."""

    def short(value: str) -> bytes:
        raw = value.encode()
        return b"\x8c" + bytes([len(raw)]) + raw

    return (
        b"\x80\x04" + short(module) + short(name) + b"\x93(" + b"".join(map(short, args)) + b"tR."
    )


def _observation_wrapping(inner: bytes) -> bytes:
    """A TimedObservation whose ``observation['x']`` is the object ``inner`` builds."""
    body = inner.removeprefix(b"\x80\x02").removesuffix(b".")
    return (
        b"\x80\x02" + _global(HELPERS, "TimedObservation") + b")\x81}(" + _text("timestamp")
        + b"G" + struct.pack(">d", 1.0) + _text("timestep") + b"J" + struct.pack("<i", 0)
        + _text("observation") + b"}(" + _text("x") + body + b"u" + b"ub."
    )  # fmt: skip


def crafted(canary: Path) -> list[tuple[str, bytes]]:
    touch = f"touch {canary}"
    py = f"open({str(canary)!r}, 'w').write('pwned')"
    out: list[tuple[str, bytes]] = []
    for module, name, args in [
        ("os", "system", (touch,)),
        ("posix", "system", (touch,)),
        ("nt", "system", (touch,)),
        ("subprocess", "check_call", (touch,)),
        ("subprocess", "getoutput", (touch,)),
        ("subprocess", "Popen", (touch,)),
        ("builtins", "eval", (py,)),
        ("builtins", "exec", (py,)),
        ("__builtin__", "eval", (py,)),
        ("builtins", "open", (str(canary), "w")),
        ("io", "open", (str(canary), "w")),
        ("pathlib", "Path", (str(canary),)),
        ("builtins", "__import__", ("os",)),
        ("importlib", "import_module", ("os",)),
        ("runpy", "run_path", (str(canary),)),
        ("code", "InteractiveInterpreter", ()),
        ("pty", "spawn", (touch,)),
        ("shutil", "copy", ("/etc/hostname", str(canary))),
        ("pickle", "loads", (py,)),
        ("_pickle", "loads", (py,)),
        ("torch.storage", "_load_from_bytes", (py,)),
        ("torch", "load", (str(canary),)),
        ("torch._utils", "_rebuild_tensor_v2", ()),
        ("torch", "tensor", ()),
        ("numpy", "load", (str(canary),)),
        ("numpy.lib.npyio", "load", (str(canary),)),
        ("numpy", "fromfile", (str(canary),)),
        ("numpy.core.multiarray", "_reconstruct_evil", ()),
        ("numpy._core.multiarray", "frombuffer", ()),
        ("copyreg", "_reconstructor", ()),
        ("functools", "partial", ()),
        ("operator", "attrgetter", ("__globals__",)),
        ("builtins", "getattr", ()),
        ("builtins", "type", ()),
        ("types", "FunctionType", ()),
        ("ctypes", "CDLL", ("libc.so.6",)),
        ("lerobot.async_inference.helpers", "get_logger", ("x",)),
        ("lerobot.async_inference.helpers", "TimedAction", ()),
        ("lerobot.async_inference.helpers.os", "system", (touch,)),
        ("lerobot.async_inference.robot_client", "RobotClient", ()),
        ("lerobot.configs.types", "PolicyFeature", ()),
    ]:
        out.append((f"{module}.{name} (GLOBAL)", _call(module, name, *args)))
        out.append((f"{module}.{name} (STACK_GLOBAL)", _stack_call(module, name, *args)))
        out.append(
            (
                f"{module}.{name} inside an observation",
                _observation_wrapping(_call(module, name, *args)),
            )
        )
    out += _numpy_abuse(canary) + _inert_abuse(canary) + _opcode_abuse(canary)
    return out


P2 = b"\x80\x02"
RECON = _global("numpy._core.multiarray", "_reconstruct")
NDARRAY, DTYPE = _global("numpy", "ndarray"), _global("numpy", "dtype")
F4 = DTYPE + b"(" + _text("f4") + b"K\x00K\x01tR"  # numpy.dtype("f4", False, True)
NO_FIELDS = b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb"
LE_STATE = b"(K\x03" + _text("<") + NO_FIELDS
BIG = b"J\xff\xff\xff\x7f"  # BININT 2**31 - 1


def _system(canary: Path) -> bytes:
    """``os.system("touch canary")``, as a fragment (no PROTO, no STOP)."""
    return _call("os", "system", f"touch {canary}")[2:-1]


def _array(shape: bytes, dtype: bytes, data: bytes, dtype_state: bytes = LE_STATE) -> bytes:
    """``_reconstruct(ndarray, (0,), b"b")`` and its BUILD with (1, shape, dtype, False, data)."""
    head = P2 + RECON + b"(" + NDARRAY + b"K\x00\x85C\x01btR"
    return head + b"(K\x01" + shape + dtype + dtype_state + b"\x89" + data + b"tb."


def _dtype(code: str) -> bytes:
    return DTYPE + b"(" + _text(code) + b"K\x00K\x01tR"


def _numpy_abuse(canary: Path) -> list[tuple[str, bytes]]:
    one, data4 = b"K\x01\x85", b"C\x04abcd"
    scalar1 = _global("numpy.core.multiarray", "scalar")
    scalar2 = _global("numpy._core.multiarray", "scalar")
    frombuffer = _global("numpy.core.numeric", "_frombuffer")
    fields = (
        b"(K\x03"
        + _text("|")
        + b"N("
        + _text("a")
        + b"t}NJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb"
    )
    return [
        ("object dtype array", _array(one, _dtype("O8"), b"]" + _system(canary) + b"a")),
        ("array with list data", _array(one, F4, b"]G" + struct.pack(">d", 1.0) + b"a")),
        ("array data too short", _array(b"J\x00\x00\x00\x10\x85", F4, data4)),
        ("array shape of 5 dims", _array(b"(K\x01K\x01K\x01K\x01K\x01t", F4, data4)),
        ("array negative shape", _array(b"J\xff\xff\xff\xff\x85", F4, data4)),
        ("array shape overflowing int64", _array(b"(" + BIG * 4 + b"t", F4, data4)),
        ("structured dtype", _array(one, _dtype("V8"), b"C\x08abcdefgh")),
        ("dtype state with fields", _array(one, F4, data4, fields)),
        ("dtype state not a tuple", _array(one, F4, data4, _system(canary) + b"b")),
        ("_reconstruct of a huge array", P2 + RECON + b"(" + NDARRAY + b"J\x00\x00\x00\x40\x85C\x01btR."),  # noqa: E501
        ("_reconstruct of os.system", P2 + RECON + b"(" + _global("os", "system") + b"K\x00\x85C\x01btR."),  # noqa: E501
        ("ndarray called directly", P2 + NDARRAY + b"(J\x00\x00\x00\x40J\x00\x00\x00\x40tR."),
        ("ndarray NEWOBJ", P2 + NDARRAY + b")\x81."),
        ("scalar of object dtype", P2 + scalar2 + b"(" + _dtype("O8") + _system(canary) + b"tR."),
        ("scalar of the wrong size", P2 + scalar1 + b"(" + F4 + b"C\x02abtR."),
        ("frombuffer of a huge shape", P2 + frombuffer + b"(" + data4 + F4 + b"(" + BIG * 4 + b"t" + _text("C") + b"tR."),  # noqa: E501
    ]  # fmt: skip


def _inert_abuse(canary: Path) -> list[tuple[str, bytes]]:
    observation = _global(HELPERS, "TimedObservation")
    return [
        ("inert class with call arguments", P2 + observation + b"(" + _text(f"touch {canary}") + b"tR."),  # noqa: E501
        ("inert class, unknown fields", P2 + observation + b")\x81}(" + _text("__class__") + _global("os", "system") + b"ub."),  # noqa: E501
        ("inert class, state not a dict", P2 + observation + b")\x81" + _system(canary) + b"b."),
        ("inert class via INST", b"(i" + HELPERS.encode() + b"\nTimedObservation\n."),
    ]  # fmt: skip


def _colliding_keys(count: int) -> bytes:
    """A dict of ``count`` ints that all hash alike (multiples of 2**61 - 1)."""
    keys = (
        b"\x8a\x0a" + (k * (2**61 - 1)).to_bytes(10, "little", signed=True) + b"N"
        for k in range(1, count)
    )
    return P2 + b"}(" + b"".join(keys) + b"u."  # fmt: skip


def _opcode_abuse(canary: Path) -> list[tuple[str, bytes]]:
    touch = f"touch {canary}"
    return [
        ("os.system via INST", b"(" + _text(touch) + b"ios\nsystem\n."),
        ("os.system via OBJ", P2 + b"(" + _global("os", "system") + _text(touch) + b"o."),
        ("persistent id", P2 + _text(touch) + b"Q."),
        ("persistent id (text)", b"P" + touch.encode() + b"\n."),
        ("extension code 1", P2 + b"\x82\x01."),
        ("extension code 2", P2 + b"\x83\x01\x02."),
        ("extension code 4", P2 + b"\x84\x01\x02\x03\x04."),
        ("deep nesting", P2 + b"]" * 200_000 + b"a" * 199_999 + b"."),
        ("deep tuples", P2 + b"(" * 100_000 + b"t" * 100_000 + b"."),
        ("memo get of nothing", P2 + b"h\x05."),
        ("memo put at 2**31 (a 16 GiB memo)", P2 + b"Nr\xff\xff\xff\x7f."),
        ("memo put at 2**24", P2 + b"Nr\x00\x00\x00\x01."),
        ("text memo put at 10**12", b"N p1000000000000\n."),
        ("dict of colliding int keys", _colliding_keys(20_000)),
        ("long memo get", P2 + b"j\xff\xff\xff\x7f."),
        ("BINBYTES8 of 2**60", b"\x80\x04\x8e" + struct.pack("<Q", 2**60) + b"ab."),
        ("LONG4 of 2**31", P2 + b"\x8b" + struct.pack("<i", 2**31 - 1) + b"ab."),
        ("FRAME of 2**60", b"\x80\x04\x95" + struct.pack("<Q", 2**60) + b"."),
        ("empty payload", b""),
        ("not a pickle", b"GET / HTTP/1.1\r\n\r\n"),
        ("protocol 6", b"\x80\x06N."),
        ("stop without a value", b"."),
        ("truncated call", _call("os", "system", touch)[:-3]),
        ("a bare list", pickle.dumps([1, 2, 3])),
        ("a bare dict", pickle.dumps({"timestep": 1})),
        ("None", pickle.dumps(None)),
    ]


def mutated(valid: bytes, count: int, seed: int, canary: Path) -> Iterator[tuple[str, bytes]]:
    """``count`` mutants of ``valid``: byte flips, inserts, cuts, hostile splices."""
    rng = random.Random(seed)
    splices = [
        _global("os", "system") + _text(f"touch {canary}") + b"\x85R",
        _global("builtins", "eval") + _text(f"open({str(canary)!r},'w')") + b"\x85R",
        b"\x8c\x02os\x8c\x06system\x93" + _text(f"touch {canary}") + b"\x85R",
    ]
    for i in range(count):
        data = bytearray(valid)
        kind = rng.choice(("flip", "insert", "cut", "splice", "truncate"))
        if kind == "flip":
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] = rng.randrange(256)
        elif kind == "insert":
            at = rng.randrange(len(data))
            data[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif kind == "cut":
            at = rng.randrange(len(data))
            del data[at : at + rng.randint(1, 32)]
        elif kind == "splice":
            at = rng.randrange(2, len(data))
            data[at:at] = rng.choice(splices)
        else:
            del data[rng.randrange(len(data)) :]
        yield f"mutant {i} ({kind})", bytes(data)


def corpus(valid: bytes, canary: Path, count: int, seed: int = 0) -> list[tuple[str, bytes]]:
    """The crafted cases, then mutants of ``valid`` up to ``count`` in all."""
    cases = crafted(canary)
    return cases + list(mutated(valid, max(0, count - len(cases)), seed, canary))
