"""Exact matching on OpenCL: the exact ``NB`` nearest rows of every model, for every query feature.

``NB`` = 2 is the paper's GPU matcher (``brute``'s two nearest per model); ``NB`` = k gives the exact global
k nearest (``exact``, the ``moped`` rule computed exactly: ``common.detect.matching.global_top_k``). One program is
built per ``NB``, when first asked for.

The kernel computes exactly what ``common.detect.matching.exact_nearest_per_model`` computes in numpy, bit for bit:
dot products of the uint8 descriptors in float32 are exact integers (every partial sum is below 2^24,
whatever the order or fusion), and the distance 2 - 2 ((q.d x 1/|q|) x 1/|d|) is formed from them by the
same correctly rounded float32 operations in the same order (``FP_CONTRACT OFF`` outside the dot products:
no fused multiply-add there), from the same host-computed inverse norms. Rows are scanned in order, and each
goes into the sorted per-lane list of ``NB`` best at the first place where it is strictly nearer, the rest
shifting down: ties go to the lower row, as numpy's ``argmin`` does, and a model of fewer than ``NB`` rows
leaves -1 / inf.

Blocking: one work-item owns ``QB * VW`` queries (``QB`` vectors of ``VW`` lanes, the queries stored
transposed so that a vector load reads one component of ``VW`` queries) and one model; it walks the
model's rows ``RD`` at a time, keeping ``QB x RD`` vector accumulators in registers, each database value
loaded once and broadcast over the lanes, then updates the per-lane best ``NB``.
"""
from __future__ import annotations

import sys

import numpy as np

from common.detect.config import MatchingConfig
from common.models.database import ModelDatabase

KERNEL = r"""
#pragma OPENCL FP_CONTRACT OFF
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define floatV CAT(float, VW)
#define intV CAT(int, VW)
/* Plain operators rather than builtins (vload, select, fma, fmax, min): PoCL's CPU build calls those
   out of line. Vector accesses are aligned: offsets are multiples of QB * VW floats. */
#define LOAD(p) (*(__global const floatV *)(p))

__kernel void nearest(__global const float *qT,      /* 128 x qpad: component k of query q at k * qpad + q */
                          __global const float *inv_q,   /* qpad */
                          __global const float *rows,    /* F x 128, exact integers */
                          __global const float *inv_r,   /* F */
                          __global const int *offsets,   /* M + 1 */
                          const int qpad,
                          __global int *best_rows,       /* M x NB x qpad */
                          __global float *best_d)        /* M x NB x qpad */
{
    const int q0 = get_global_id(0) * (QB * VW);
    const int m = get_global_id(1);
    const int start = offsets[m], end = offsets[m + 1];
    floatV bd[QB][NB], iq[QB];
    intV br[QB][NB];
    #pragma unroll
    for (int b = 0; b < QB; ++b) {
        #pragma unroll
        for (int i = 0; i < NB; ++i) {
            bd[b][i] = (floatV)(INFINITY);
            br[b][i] = (intV)(-1);
        }
        iq[b] = LOAD(inv_q + q0 + b * VW);
    }
    {
        for (int c0 = start; c0 < end; c0 += RD) {
            floatV acc[QB][RD];
            __global const float *p[RD];
            #pragma unroll
            for (int j = 0; j < RD; ++j) {
                p[j] = rows + (size_t)(c0 + j < end ? c0 + j : end - 1) * 128;
                #pragma unroll
                for (int b = 0; b < QB; ++b) acc[b][j] = (floatV)(0.0f);
            }
            for (int k = 0; k < 128; ++k) {
                #pragma OPENCL FP_CONTRACT ON
                /* fused or not, these sums of integer products stay exact integers below 2^24 */
                floatV qv[QB];
                #pragma unroll
                for (int b = 0; b < QB; ++b) qv[b] = LOAD(qT + (size_t)k * qpad + q0 + b * VW);
                #pragma unroll
                for (int j = 0; j < RD; ++j) {
                    const floatV x = (floatV)(p[j][k]);
                    #pragma unroll
                    for (int b = 0; b < QB; ++b) acc[b][j] = qv[b] * x + acc[b][j];
                }
            }
            #pragma unroll
            for (int j = 0; j < RD; ++j) {
                if (c0 + j >= end) break;
                const float ir = inv_r[c0 + j];
                const intV r = (intV)(c0 + j);
                #pragma unroll
                for (int b = 0; b < QB; ++b) {
                    floatV t = acc[b][j] * iq[b];
                    t = t * ir;
                    floatV d = 2.0f - 2.0f * t;
                    d = d < 0.0f ? (floatV)(0.0f) : d;
                    /* insertion into the sorted list: lt[i] implies lt[i + 1]; place i takes place
                       i - 1's entry where d goes before that, d where it goes first at i */
                    intV lt[NB];
                    #pragma unroll
                    for (int i = 0; i < NB; ++i) lt[i] = d < bd[b][i];
                    #pragma unroll
                    for (int i = NB - 1; i > 0; --i) {
                        bd[b][i] = lt[i - 1] ? bd[b][i - 1] : (lt[i] ? d : bd[b][i]);
                        br[b][i] = lt[i - 1] ? br[b][i - 1] : (lt[i] ? r : br[b][i]);
                    }
                    bd[b][0] = lt[0] ? d : bd[b][0];
                    br[b][0] = lt[0] ? r : br[b][0];
                }
            }
        }
    }
    #pragma unroll
    for (int b = 0; b < QB; ++b) {
        #pragma unroll
        for (int i = 0; i < NB; ++i) {
            const size_t o = ((size_t)m * NB + i) * qpad + q0 + b * VW;
            *(__global intV *)(best_rows + o) = br[b][i];
            *(__global floatV *)(best_d + o) = bd[b][i];
        }
    }
}
"""

# (VW, QB, RD, work-group size) per device type. CPU: float16 maps onto AVX-512 registers, 2 x 8
# accumulators, one work-item per group (PoCL was 2x slower looping over larger groups); tuned on PoCL
# (5.5k x 20k: 16/2/8 247 ms, 16/3/6 251, 16/2/12 272, 16/4/4 296, 16/1/8 358, 8/4/8 500). GPU: a starting
# point with the driver's group size, untested (no GPU was available).
BLOCKING = {"cpu": (16, 2, 8, (1, 1)), "gpu": (4, 1, 8, None)}


def list_devices():
    """Every OpenCL device as (index, "platform: device", device); empty when OpenCL has none."""
    try:
        import pyopencl as cl
    except ImportError:
        return []
    try:
        platforms = cl.get_platforms()
    except cl.Error:  # no platform: clGetPlatformIDs fails with PLATFORM_NOT_FOUND_KHR
        return []
    out = []
    for platform in platforms:
        try:
            devices = platform.get_devices()
        except cl.Error:  # DEVICE_NOT_FOUND
            devices = []
        out.extend((f"{platform.name.strip()}: {d.name.strip()}", d) for d in devices)
    return [(i, name, d) for i, (name, d) in enumerate(out)]


def choose_device(choice: str = ""):
    """The device ``choice`` names: an index into ``list_devices()`` or a case-insensitive substring of
    "platform: device"; empty: the first GPU, else the first device. Returns (device, None) or
    (None, reason) when there is none."""
    devices = list_devices()
    if not devices:
        return None, "no OpenCL device found"
    if not choice:
        import pyopencl as cl
        gpus = [d for _, _, d in devices if d.type & cl.device_type.GPU]
        return (gpus or [devices[0][2]])[0], None
    if choice.strip().isdigit() and int(choice) < len(devices):
        return devices[int(choice)][2], None
    found = [d for _, name, d in devices if choice.lower() in name.lower()]
    if found:
        return found[0], None
    names = ", ".join(f"{i} '{name}'" for i, name, _ in devices)
    return None, f"no OpenCL device matches '{choice}' (devices: {names})"


class OpenCLMatcher:
    """The database's rows on one OpenCL device, and the kernel built for it."""

    def __init__(self, device, rows: np.ndarray, inv_rows: np.ndarray, offsets: np.ndarray):
        import pyopencl as cl
        self.cl = cl
        self.context = cl.Context([device])
        self.queue = cl.CommandQueue(self.context)
        kind = "gpu" if device.type & cl.device_type.GPU else "cpu"
        self.vw, self.qb, self.rd, self.local_size = BLOCKING[kind]
        self._kernels = {}
        self.nmodels = len(offsets) - 1
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        # a buffer may not be empty: pad with one unused row
        self._rows = cl.Buffer(self.context, flags, hostbuf=np.ascontiguousarray(
            rows if len(rows) else np.zeros((1, 128), np.float32), np.float32))
        self._inv_rows = cl.Buffer(self.context, flags, hostbuf=np.ascontiguousarray(
            inv_rows if len(inv_rows) else np.zeros(1, np.float32), np.float32))
        self.offsets = np.asarray(offsets)
        self._offsets = cl.Buffer(self.context, flags, hostbuf=offsets.astype(np.int32))

    def kernel(self, nb: int):
        """The kernel keeping the ``nb`` best per model, its program built on first use."""
        if nb not in self._kernels:
            options = [f"-DVW={self.vw}", f"-DQB={self.qb}", f"-DRD={self.rd}", f"-DNB={nb}"]
            program = self.cl.Program(self.context, KERNEL).build(options=options)
            self._kernels[nb] = self.cl.Kernel(program, "nearest")
        return self._kernels[nb]

    def build_problem(self) -> str | None:
        """None when the device builds the kernel, else why not in one line: the compiler's first error
        (PoCL's LLVM names no target for a CPU newer than itself: "unknown target CPU 'generic'")."""
        try:
            self.kernel(2)
        except self.cl.Error as error:
            log = [line.strip() for line in str(error).splitlines() if "error:" in line]
            device = self.context.devices[0].name.strip()
            return f"OpenCL device '{device}' cannot build the matching kernel ({(log or str(error).splitlines())[0]})"
        return None

    def two_nearest(self, queries: np.ndarray, inv_queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As ``exact_two_nearest``: rows (Q, M, 2) int64 (-1 where a model has < 2 rows), squared
        distances (Q, M, 2) float32, for uint8 (or exact-integer float) ``queries``."""
        rows, dists = self.nearest(queries, inv_queries, 2)
        small = np.diff(self.offsets) < 2
        rows[:, small] = -1
        dists[:, small] = np.inf
        return rows, dists

    def nearest(self, queries: np.ndarray, inv_queries: np.ndarray, nb: int) -> tuple[np.ndarray, np.ndarray]:
        """As ``exact_nearest_per_model``: rows (Q, M, nb) int64 (-1 past a model's rows), squared
        distances (Q, M, nb) float32, for uint8 (or exact-integer float) ``queries``."""
        cl = self.cl
        nq, step = len(queries), self.vw * self.qb
        qpad = max(step, -(-nq // step) * step)
        qT = np.zeros((128, qpad), np.float32)
        qT[:, :nq] = queries.T
        inv = np.ones(qpad, np.float32)
        inv[:nq] = inv_queries
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        qT_buf = cl.Buffer(self.context, flags, hostbuf=qT)
        inv_buf = cl.Buffer(self.context, flags, hostbuf=inv)
        best_rows = np.empty((self.nmodels, nb, qpad), np.int32)
        best_d = np.empty((self.nmodels, nb, qpad), np.float32)
        rows_buf = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, best_rows.nbytes)
        d_buf = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, best_d.nbytes)
        self.kernel(nb)(self.queue, (qpad // step, self.nmodels), self.local_size, qT_buf, inv_buf, self._rows,
                    self._inv_rows, self._offsets, np.int32(qpad), rows_buf, d_buf)
        cl.enqueue_copy(self.queue, best_rows, rows_buf)
        cl.enqueue_copy(self.queue, best_d, d_buf)
        self.queue.finish()
        rows = best_rows[:, :, :nq].transpose(2, 0, 1).astype(np.int64)
        return rows, np.ascontiguousarray(best_d[:, :, :nq].transpose(2, 0, 1))


def opencl_matcher(db: ModelDatabase, config: MatchingConfig, rows: np.ndarray,
                   inv_rows: np.ndarray) -> OpenCLMatcher | None:
    """An ``OpenCLMatcher`` on ``config.opencl_device`` that has built its kernel, or None after one
    warning line on stderr (no such device, or it cannot build the kernel)."""
    device, reason = choose_device(config.opencl_device)
    matcher = None if device is None else OpenCLMatcher(device, rows, inv_rows, db.offsets)
    reason = reason if matcher is None else matcher.build_problem()
    if reason is not None:
        print(f"moped: warning: {reason}: matching with 'exact' on the CPU instead (identical matches)",
              file=sys.stderr)
        return None
    return matcher
