"""C from compiled code: an address as a pointer, a C function called at its address.

Numba intrinsics for the kernels that publish without the GIL (``sim.rtblock``: the tuner's
samples from the real-time block's call; ``ros.rt_publish``: the publishing queue's sender),
inlined into them (their cache depends on this module: ``virtual_cavity.jit.KERNEL_MODULES``).
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@intrinsic
def as_ptr(typingctx, addr):
    """The address ``addr`` (int64) as a ``void *``."""
    sig = types.voidptr(types.int64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], ir.IntType(8).as_pointer())
    return sig, codegen


@intrinsic
def call3(typingctx, fn, a, b, c):
    """``fn(a, b, c)``: the C function at address ``fn`` with three pointer-sized integer
    arguments and an ``int`` result (``rcl_publish_serialized_message``; ``clock_gettime``
    takes two, the third is ignored by the x86-64 and AArch64 calling conventions)."""
    sig = types.int64(types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(ir.IntType(32), [i64, i64, i64])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.sext(builder.call(f, list(args[1:])), i64)
    return sig, codegen


@intrinsic
def call4(typingctx, fn, a, b, c, d):
    """``fn(a, b, c, d)``: the C function at address ``fn`` with four pointer-sized integer
    arguments and an ``int`` result (``rcl_take_serialized_message``)."""
    sig = types.int64(types.int64, types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(ir.IntType(32), [i64, i64, i64, i64])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.sext(builder.call(f, list(args[1:])), i64)
    return sig, codegen
