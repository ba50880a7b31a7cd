"""MuJoCo's C functions and MjData's arrays, from numba-compiled code.

The 1 kHz physics step is one compiled call (:func:`ultradp.sim.scene._physics_step`): each
array handed to a compiled function costs about half a microsecond to check, and a step
touches a dozen of MjData's arrays and five MuJoCo functions. The step therefore receives
addresses: of MuJoCo's functions in the library the Python bindings loaded (:data:`FUNCTIONS`)
and of the MjData arrays it reads and writes (:func:`field_addresses`), and views them here.
Addresses, not pointers baked into the compiled code, so numba's on-disk cache stays valid
from one process to the next.

A run of compiled 1 kHz steps (``ScanEnv._compiled_ticks``) likewise receives one table of
``(address, rows, columns)`` for every array it works on (:func:`table_row`), kept from run to
run (:class:`CachedAddressTable`: a row is made again when its array is another object). An
address is valid while its array, ``MjModel`` or ``MjData`` lives and is not reallocated: the
table holds its arrays, and their owners keep the model and data. Compiled
code views a row with :func:`table_flat`, :func:`table_matrix` or :func:`table_ints`, never with
a closure of its own: numba drops the stores made through an array that a closure returned
(found 2026-12-25: a closure's view written and not read again in the same function).
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

_LIBRARY = ctypes.CDLL(str(Path(mujoco.__file__).parent / f"libmujoco.so.{mujoco.__version__}"))
# Indices into FUNCTIONS.
STEP1, STEP2, OBJECT_VELOCITY, OBJECT_ACCELERATION, KINEMATICS, COM_POS, COM_VEL, RNE, JAC_SITE = range(9)
FUNCTIONS = np.array(
    [
        ctypes.cast(getattr(_LIBRARY, name), ctypes.c_void_p).value
        for name in (
            "mj_step1",
            "mj_step2",
            "mj_objectVelocity",
            "mj_objectAcceleration",
            "mj_kinematics",
            "mj_comPos",
            "mj_comVel",
            "mj_rne",
            "mj_jacSite",
        )
    ],
    dtype=np.int64,
)


def field_addresses(data: mujoco.MjData, names: tuple[str, ...]) -> np.ndarray:
    """The addresses of these MjData arrays (float64), for :func:`float64_view`."""
    arrays = [getattr(data, name) for name in names]
    if any(a.dtype != np.float64 or not a.flags.c_contiguous for a in arrays):
        raise TypeError(f"MjData fields {names} must all be contiguous float64 arrays")
    return np.array([a.ctypes.data for a in arrays], dtype=np.int64)


def _pointer_to(element: types.Type):
    """An intrinsic that turns an address (int64) into a pointer to ``element``."""

    @intrinsic
    def pointer(typingctx, address):
        signature = types.CPointer(element)(types.int64)

        def codegen(context, builder, sig, args):
            return builder.inttoptr(args[0], context.get_value_type(types.CPointer(element)))

        return signature, codegen

    return pointer


_float64_pointer, _int64_pointer = _pointer_to(types.float64), _pointer_to(types.int64)


@numba.njit(cache=True, inline="always")
def float64_view(address, n):  # pragma: no cover - compiled
    """The ``n`` float64 values at ``address`` as an array (no copy)."""
    return numba.carray(_float64_pointer(address), (n,))


@numba.njit(cache=True, inline="always")
def float64_rows(address, rows, cols):  # pragma: no cover - compiled
    """The ``rows`` × ``cols`` float64 values at ``address`` (C order) as an array (no copy)."""
    return numba.carray(_float64_pointer(address), (rows, cols))


@numba.njit(cache=True, inline="always")
def int64_view(address, n):  # pragma: no cover - compiled
    """The ``n`` int64 values at ``address`` as an array (no copy)."""
    return numba.carray(_int64_pointer(address), (n,))


@numba.njit(cache=True, inline="always")
def table_flat(table, row):  # pragma: no cover - compiled
    """The float64 array of row ``row`` of an address table (:func:`table_row`), flat (no copy)."""
    return float64_view(table[row, 0], table[row, 1] * table[row, 2])


@numba.njit(cache=True, inline="always")
def table_matrix(table, row):  # pragma: no cover - compiled
    """The float64 array of row ``row`` of an address table, rows × columns (no copy)."""
    return float64_rows(table[row, 0], table[row, 1], table[row, 2])


@numba.njit(cache=True, inline="always")
def table_ints(table, row):  # pragma: no cover - compiled
    """The int64 array of row ``row`` of an address table, flat (no copy)."""
    return int64_view(table[row, 0], table[row, 1] * table[row, 2])


def table_row(array: np.ndarray) -> tuple[int, int, int]:
    """``(address, rows, columns)`` of a contiguous float64 or int64 array (one row if 1-D), for
    an address table that a compiled function views with :func:`float64_rows` and the like."""
    if array.dtype not in (np.float64, np.int64) or not array.flags.c_contiguous:
        raise TypeError(f"an address table takes contiguous float64 or int64 arrays, not {array.dtype}")
    rows, cols = (1, array.size) if array.ndim == 1 else (array.shape[0], array.size // array.shape[0])
    return array.ctypes.data, rows, cols


def address_table(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """The address table of ``arrays``: a :func:`table_row` each, int64, one row per array."""
    return np.array([table_row(a) for a in arrays], dtype=np.int64)


class CachedAddressTable:
    """An address table kept from one compiled run to the next: a row is made again only where
    its array is another object than the last run's. The table holds every array it names, so
    each one's data stays where its row says (a numpy array's data moves only if it is resized,
    which its other references forbid; the arrays given are not reshaped in place)."""

    def __init__(self):
        self._arrays: list[np.ndarray | None] = []
        self._table = np.empty((0, 3), np.int64)

    def of(self, arrays: Sequence[np.ndarray]) -> np.ndarray:
        """The table of ``arrays`` (as :func:`address_table` makes it); valid until the next call."""
        if len(arrays) != len(self._arrays):
            self._arrays, self._table = [None] * len(arrays), np.empty((len(arrays), 3), np.int64)
        for i, array in enumerate(arrays):
            if array is not self._arrays[i]:
                self._table[i] = table_row(array)
                self._arrays[i] = array
        return self._table


# What a C function's argument is, for _call: a pointer to a MuJoCo struct (mjModel*, mjData*)
# passed as the int64 address it is, an int, or an address of float64 values.
_C_TYPES = {"struct*": ir.IntType(64), "int": ir.IntType(32), "double*": ir.DoubleType().as_pointer()}


def _call(context, builder, function, kinds, values):
    """Emit a call of the ``void`` C function at address ``function`` with the int64 ``values``,
    each made the C type its entry of ``kinds`` names (:data:`_C_TYPES`)."""
    converted = []
    for kind, value in zip(kinds, values, strict=True):
        if kind == "int":
            value = builder.trunc(value, _C_TYPES[kind])
        elif kind == "double*":
            value = builder.inttoptr(value, _C_TYPES[kind])
        converted.append(value)
    callee = ir.FunctionType(ir.VoidType(), [_C_TYPES[kind] for kind in kinds])
    builder.call(builder.inttoptr(function, callee.as_pointer()), converted)
    return context.get_dummy_value()


def _int64s(n: int):
    """The typing of a call with ``n`` int64 arguments (the function's address first), void."""
    return types.void(*[types.int64] * n)


@intrinsic
def call_model_data(typingctx, function, model, data):
    """``function(model, data)``: mj_step1, mj_step2, mj_kinematics, mj_comPos, mj_comVel (all
    three are addresses)."""
    kinds = ("struct*", "struct*")
    return _int64s(3), lambda context, builder, sig, args: _call(context, builder, args[0], kinds, args[1:])


@intrinsic
def call_object_motion(typingctx, function, model, data, object_type, object_id, result, local):
    """``function(model, data, object_type, object_id, result, local)``: mj_objectVelocity or
    mj_objectAcceleration, ``result`` the address of 6 float64."""
    kinds = ("struct*", "struct*", "int", "int", "double*", "int")
    return _int64s(7), lambda context, builder, sig, args: _call(context, builder, args[0], kinds, args[1:])


@intrinsic
def call_rne(typingctx, function, model, data, flg_acc, result):
    """``mj_rne(model, data, flg_acc, result)``: ``result`` the address of nv float64."""
    kinds = ("struct*", "struct*", "int", "double*")
    return _int64s(5), lambda context, builder, sig, args: _call(context, builder, args[0], kinds, args[1:])


@intrinsic
def call_jac_site(typingctx, function, model, data, jacp, jacr, site):
    """``mj_jacSite(model, data, jacp, jacr, site)``: ``jacp`` and ``jacr`` the addresses of
    3 × nv float64 each."""
    kinds = ("struct*", "struct*", "double*", "double*", "int")
    return _int64s(6), lambda context, builder, sig, args: _call(context, builder, args[0], kinds, args[1:])
