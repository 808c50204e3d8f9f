r"""Fused lane loops of the compiled env step, generated for one scenario.

The chunked step of :mod:`petic_env.envs.kernel` works on rows of ``C`` envs
("lanes"): every sparse product is a sequence of row operations
``out[j] += v * x[j]``, each of which loads and stores a whole row, and the
per-env bookkeeping loops over the agents with the counts and strides read
from arrays. This module writes the hot parts out for one scenario, each as
one loop over the lanes whose body keeps the lane's values in registers and
uses the scenario's constants (matrices, neighbour sets, strides, weights) as
literals, and compiles them with numba (``cfunc``); the chunk kernel calls
them through their addresses (:func:`call_lanes`) on full chunks. The row
stride is a literal too, so LLVM vectorises the lane loops across envs.

Every formula is a call of the same law of :mod:`petic_env.laws` that the row
code calls (compiled and inlined), and every sum keeps the row code's order, so
the results are bitwise equal (``tests/test_envs_fused.py``). Each function is a module of its own that
holds only the constants it uses, written under the hash of its source to a
cache directory (``PETIC_ENV_CACHE``, else ``$XDG_CACHE_HOME/petic_env`` or
``~/.cache/petic_env``; a temporary directory when that is not writable) and
compiled with numba's cache, so configurations that differ elsewhere share it;
the reward weights are read at run time.

The functions, each ``void(a, b, c, d, e)`` on raw addresses (``pp``: the
address of an int64 array of addresses):

* ``substep(S, Nl, wb, acc, big)``: the nonlinearity terms and one Euler-Maruyama or
  Milstein step of (03)/(05) (``big[0]``: arguments beyond a kind's fast range, e.g. sine
  arguments beyond ``1e5``, where the row helpers redo the sub-step exactly);
* ``post_substep(S, yb, cost, tmp)``: :math:`y = Y S - y_c` (04) into ``yb``,
  ``cost[i] += (y_i^T P_ii y_i) dt`` and ``tmp = |y|^2``;
* ``y_and_w(S, yb, sq)`` and ``quad_w(yb, sq)``: :math:`y` and
  ``sq = y^T P y`` of the PETM (07);
* ``impulse(S, Sd, scale, fire, eff)``: the jumps of (00)/(000) on the
  agents that fire, :math:`|\Delta z_i|^2`;
* ``observe_ye(yb, gs)``: the observations' :math:`y_i` and consensus errors
  :math:`e_i = \sum_a H_{ia} y_a`;
* ``infos(pp)`` and ``rewards(pp)``: a step's fired/sent/received counts,
  the episode totals, and the rewards of the class docstring of
  :class:`~petic_env.envs.core.PeticCore`, as clients see them
  (:func:`~petic_env.laws.reward.client_reward`; ``P[6]``: the lanes' ``alive`` flags).
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
import os
import sys
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.laws import nonlinearity as nl_law
from petic_env.laws import reward as reward_law

__all__ = ["FusedLanes", "LaneSpec", "build", "cache_dir", "call_lanes", "generate_source"]

try:
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - numba is a core dependency
    intrinsic = None

if intrinsic is not None:
    def _pointer_intrinsic(dtype: Any) -> Any:
        @intrinsic
        def to_pointer(typingctx: Any, addr: Any) -> Any:
            sig = types.CPointer(dtype)(addr)

            def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
                return builder.inttoptr(args[0], context.get_value_type(types.CPointer(dtype)))
            return sig, codegen
        return to_pointer

    f64ptr = _pointer_intrinsic(types.float64)
    f32ptr = _pointer_intrinsic(types.float32)  # the float32 observations
    u8ptr = _pointer_intrinsic(types.uint8)
    i64ptr = _pointer_intrinsic(types.int64)

    @intrinsic
    def call_lanes(typingctx: Any, addr: Any, a: Any, b: Any, c: Any, d: Any, e: Any) -> Any:
        """Call the generated ``void(uint64 x 5)`` function at ``addr`` with the addresses ``a .. e``."""
        sig = types.none(addr, a, b, c, d, e)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            i64 = ir.IntType(64)
            fnty = ir.FunctionType(ir.VoidType(), [i64] * 5)
            fn = builder.inttoptr(args[0], fnty.as_pointer())
            builder.call(fn, [builder.zext(v, i64) if v.type.width < 64 else v for v in args[1:]])
            return context.get_dummy_value()
        return sig, codegen
else:  # pragma: no cover
    call_lanes = None


@dataclass(frozen=True)
class LaneSpec:
    """The constants a generated lane loop bakes in (float64).

    ``Y_*``: CSR rows of :math:`Y` (``D`` columns) and the shift ``yc``; ``q*``: upper-triangle
    triplets of :math:`P`; ``c*``/``cptr``: those of the blocks :math:`P_{ii}` (agent ``i`` owns
    ``cptr[i]:cptr[i+1]``); ``dt``: the time step.
    """

    chunk: int
    D: int
    ny: int
    N: int
    Y_ptr: tuple[int, ...]
    Y_idx: tuple[int, ...]
    Y_val: tuple[float, ...]
    yc: tuple[float, ...]
    qk: tuple[int, ...]
    ql: tuple[int, ...]
    qv: tuple[float, ...]
    ck: tuple[int, ...]
    cl: tuple[int, ...]
    cv: tuple[float, ...]
    cptr: tuple[int, ...]
    dt: float
    M_ptr: tuple[int, ...]
    M_idx: tuple[int, ...]
    M_val: tuple[float, ...]
    mc: tuple[float, ...]
    E_ptr: tuple[int, ...]
    E_idx: tuple[int, ...]
    E_val: tuple[float, ...]
    cz: tuple[float, ...]
    agent_of: tuple[int, ...]
    n0: int
    reset_form: bool
    m: int
    H: tuple[float, ...]
    neighbours: tuple[int, ...]
    in_degree: tuple[int, ...]
    team: bool
    state_dim: int
    clip: float
    ell: bool
    step_ptr: tuple[int, ...]
    step_cols: tuple[int, ...]
    ca: tuple[float, ...]
    cg: tuple[float, ...]
    ch: tuple[float, ...]
    fidx: tuple[int, ...]
    noise_index: tuple[int, ...]
    term_in: tuple[int, ...]
    term_code: tuple[int, ...]
    term_amp: tuple[float, ...]
    term_rate: tuple[float, ...]
    milstein: bool

    @classmethod
    def from_arrays(cls, chunk: int, D: int, N: int, **a: np.ndarray) -> LaneSpec:
        expected = {f.name for f in fields(cls)} - {"chunk", "D", "N", "ny"}
        if set(a) != expected:  # no silently ignored (misspelt) or missing array
            raise TypeError(f"LaneSpec.from_arrays: unexpected {sorted(set(a) - expected)}, "
                            f"missing {sorted(expected - set(a))}")

        def fl(x: np.ndarray) -> tuple[float, ...]:
            return tuple(float(v) for v in np.asarray(x, dtype=np.float64))

        def it(x: np.ndarray) -> tuple[int, ...]:
            return tuple(int(v) for v in np.asarray(x))

        return cls(chunk=int(chunk), D=int(D), ny=len(a["Y_ptr"]) - 1, N=int(N),
                   Y_ptr=it(a["Y_ptr"]), Y_idx=it(a["Y_idx"]), Y_val=fl(a["Y_val"]), yc=fl(a["yc"]),
                   qk=it(a["qk"]), ql=it(a["ql"]), qv=fl(a["qv"]), ck=it(a["ck"]), cl=it(a["cl"]),
                   cv=fl(a["cv"]), cptr=it(a["cptr"]), dt=float(a["dt"]),
                   M_ptr=it(a["M_ptr"]), M_idx=it(a["M_idx"]), M_val=fl(a["M_val"]), mc=fl(a["mc"]),
                   E_ptr=it(a["E_ptr"]), E_idx=it(a["E_idx"]), E_val=fl(a["E_val"]), cz=fl(a["cz"]),
                   agent_of=it(a["agent_of"]), n0=int(a["n0"]), reset_form=bool(a["reset_form"]),
                   m=int(a["m"]), H=fl(np.asarray(a["H"]).ravel()),
                   neighbours=it(np.asarray(a["neighbours"]).ravel()), in_degree=it(a["in_degree"]),
                   team=bool(a["team"]),
                   state_dim=int(a["state_dim"]), clip=float(a["clip"]), ell=bool(a["ell"]),
                   step_ptr=it(a["step_ptr"]), step_cols=it(np.asarray(a["step_cols"]).ravel()),
                   ca=fl(np.asarray(a["ca"]).ravel()), cg=fl(np.asarray(a["cg"]).ravel()),
                   ch=fl(np.asarray(a["ch"]).ravel()), fidx=it(a["fidx"]), noise_index=it(a["noise_index"]),
                   term_in=it(a["term_in"]), term_code=it(a["term_code"]), term_amp=fl(a["term_amp"]),
                   term_rate=fl(a["term_rate"]), milstein=bool(a["milstein"]))


def _lit(v: float) -> str:
    r = repr(float(v)) if math.isfinite(v) else f"float('{v}')"
    return f"({r})"


def _chain(var: str, start: str, terms: list[str], indent: str) -> list[str]:
    """``var = start`` then ``var = var + term`` for each term: the left-to-right order of the row code's
    ``out[j] += ...``, as statements (a nested expression of a few hundred terms exceeds Python's parser
    limits). ``var`` must hold one type in its function (numba unifies a variable's assignments)."""
    return [f"{indent}{var} = {start}"] + [f"{indent}{var} = {var} + {t}" for t in terms]


def _generator_hash() -> str:
    """Hash of this module and of the laws (:mod:`petic_env.laws`, which the generated code calls): part of
    every generated source, so a change of either compiles new files instead of loading numba's cache of
    the old ones."""
    global _GEN_HASH
    if _GEN_HASH is None:
        from petic_env import laws

        h = hashlib.sha1(usedforsecurity=False)
        h.update(Path(__file__).read_bytes())
        for path in sorted(Path(laws.__file__).parent.glob("*.py")):
            h.update(path.read_bytes())
        _GEN_HASH = h.hexdigest()[:16]
    return _GEN_HASH


_GEN_HASH: str | None = None

OUT_I_ROWS = 8  # rows of the compiled step's integer outputs (EnvKernel.__call__)

FUNCTIONS = ("substep", "post_substep", "y_and_w", "quad_w", "impulse", "observe_ye", "infos", "rewards")


def generate_source(spec: LaneSpec) -> str:
    """Python source of all the lane functions for ``spec`` (see the module docstring)."""
    return "\n".join(generate_sources(spec).values())


def generate_sources(spec: LaneSpec) -> dict[str, str]:
    """One module's source per lane function (:data:`FUNCTIONS`); each holds only the constants its function
    uses, so configurations that differ elsewhere share the compiled function."""
    L = _lit
    CH, ptr = spec.chunk, "f64ptr"
    zero = L(0.0)

    def y_rows(indent: str) -> list[str]:
        out = []
        for r in range(spec.ny):
            p0, p1 = spec.Y_ptr[r], spec.Y_ptr[r + 1]
            terms = [f"{L(spec.Y_val[p])} * x{spec.Y_idx[p]}" for p in range(p0, p1)]
            out += _chain(f"y{r}", L(-spec.yc[r]), terms, indent)
            out.append(f"{indent}yb[{r * CH} + j] = y{r}")
        return out

    def loads(indent: str) -> list[str]:
        return [f"{indent}x{d} = S[{d * CH} + j]" for d in sorted(set(spec.Y_idx))]

    def quad(var: str, p0: int, p1: int, k: tuple[int, ...], l: tuple[int, ...], v: tuple[float, ...]) -> list[str]:
        return _chain(var, zero, [f"{L(v[p])} * y{k[p]} * y{l[p]}" for p in range(p0, p1)], "        ")

    head = [
        '"""Generated by petic_env.envs.fused for one scenario (do not edit)."""',
        f"# generator {_generator_hash()}",
        "import numpy as np",
        "from numba import carray, cfunc, types",
        "from petic_env.envs.fused import f32ptr, f64ptr, i64ptr, u8ptr",
        "from petic_env.laws import impulse as impulse_law",
        "from petic_env.laws import nonlinearity as nl_law",
        "from petic_env.laws import reward as reward_law",
        "from petic_env.laws import sde",
        "",
        *[f"g{c} = nl_law.ELEMENTWISE[{c}].g" for c in range(len(nl_law.ELEMENTWISE))],
        *[f"fast{c} = nl_law.ELEMENTWISE[{c}].fast or nl_law.ELEMENTWISE[{c}].g"
          for c in range(len(nl_law.ELEMENTWISE))],
        "",
        "SIG = types.void(types.uint64, types.uint64, types.uint64, types.uint64, types.uint64)",
        "",
    ]
    post = ["@cfunc(SIG, cache=True)", "def post_substep(pS, py, pc, pt, unused):",
            f"    S = carray({ptr}(pS), ({spec.D * CH},))", f"    yb = carray({ptr}(py), ({max(spec.ny, 1) * CH},))",
            f"    cost = carray({ptr}(pc), ({spec.N * CH},))", f"    tmp = carray({ptr}(pt), ({CH},))",
            f"    for j in range({CH}):"]
    post += loads("        ") + y_rows("        ")
    for i in range(spec.N):
        post += quad("q", spec.cptr[i], spec.cptr[i + 1], spec.ck, spec.cl, spec.cv)
        post.append(f"        cost[{i * CH} + j] += reward_law.tracking_increment(q, {L(spec.dt)})")
    post += _chain("t2", zero, [f"y{r} * y{r}" for r in range(spec.ny)], "        ")
    post.append("        tmp[j] = t2")
    nq = len(spec.qk)
    yw = ["@cfunc(SIG, cache=True)", "def y_and_w(pS, py, pq, unused1, unused2):",
          f"    S = carray({ptr}(pS), ({spec.D * CH},))", f"    yb = carray({ptr}(py), ({max(spec.ny, 1) * CH},))",
          f"    sq = carray({ptr}(pq), ({CH},))", f"    for j in range({CH}):"]
    yw += loads("        ") + y_rows("        ")
    yw += quad("w", 0, nq, spec.qk, spec.ql, spec.qv) + ["        sq[j] = w"]
    qw = ["@cfunc(SIG, cache=True)", "def quad_w(py, pq, unused1, unused2, unused3):",
          f"    yb = carray({ptr}(py), ({max(spec.ny, 1) * CH},))", f"    sq = carray({ptr}(pq), ({CH},))",
          f"    for j in range({CH}):"]
    qw += [f"        y{r} = yb[{r * CH} + j]" for r in sorted(set(spec.qk) | set(spec.ql))]
    qw += quad("w", 0, nq, spec.qk, spec.ql, spec.qv) + ["        sq[j] = w"]
    nz, N, D = len(spec.agent_of), spec.N, spec.D
    imp = ["@cfunc(SIG, cache=True)", "def impulse(pS, pSd, pscale, pfire, peff):",
           f"    S = carray({ptr}(pS), ({D * CH},))", f"    Sd = carray({ptr}(pSd), ({D * CH},))",
           f"    scale = carray({ptr}(pscale), ({N * CH},))", f"    fire = carray(u8ptr(pfire), ({N * CH},))",
           f"    eff = carray({ptr}(peff), ({N * CH},))", f"    for j in range({CH}):"]
    imp += [f"        x{c} = Sd[{c * CH} + j]" for c in sorted(set(spec.M_idx))]
    if spec.reset_form:
        imp += [f"        s{c} = S[{c * CH} + j]" for c in sorted(set(spec.E_idx))]
    for i in range(N):
        imp.append(f"        f{i} = fire[{i * CH} + j] != 0")
        imp.append(f"        sc{i} = scale[{i * CH} + j]")
        imp.append(f"        e{i} = {zero}")
    for jz in range(nz):
        p0, p1 = spec.M_ptr[jz], spec.M_ptr[jz + 1]
        ag, row = spec.agent_of[jz], (spec.n0 + jz) * CH
        imp += _chain("u", L(-spec.mc[jz]), [f"{L(spec.M_val[p])} * x{spec.M_idx[p]}" for p in range(p0, p1)],
                      "        ")
        if spec.reset_form:
            q0, q1 = spec.E_ptr[jz], spec.E_ptr[jz + 1]
            imp += _chain("z", L(-spec.cz[jz]), [f"{L(spec.E_val[p])} * s{spec.E_idx[p]}" for p in range(q0, q1)],
                          "        ")
            imp.append(f"        v = impulse_law.impulse_jump(u, sc{ag}, z, True)")
        else:
            imp.append(f"        v = impulse_law.impulse_jump(u, sc{ag}, {zero}, False)")
        imp.append(f"        s = S[{row} + j]")
        imp.append(f"        S[{row} + j] = s + v if f{ag} else s")
        imp.append(f"        e{ag} = e{ag} + reward_law.effort_increment(v) if f{ag} else e{ag}")
    imp += [f"        eff[{i * CH} + j] = e{i}" for i in range(N)]
    m, SD, od = spec.m, spec.state_dim, reward_law.observation_size(spec.m)
    clip = repr(float(spec.clip))
    err = ["@cfunc(SIG, cache=True)", "def observe_ye(py, pg, unused1, unused2, unused3):",
           f"    yb = carray({ptr}(py), ({max(spec.ny, 1) * CH},))", f"    gs = carray(f32ptr(pg), ({SD * CH},))",
           f"    for j in range({CH}):", f"        g = j * {SD}"]
    err += [f"        y{r} = yb[{r * CH} + j]" for r in range(N * m)]
    for i in range(N):
        for k in range(m):
            terms = [f"{L(spec.H[i * N + a])} * y{a * m + k}" for a in range(N) if spec.H[i * N + a] != 0.0]
            err += _chain("e", zero, terms, "        ")
            err += [f"        gs[g + {i * od + k}] = reward_law.observation_entry(y{i * m + k}, {clip})",
                    f"        gs[g + {i * od + m + k}] = reward_law.observation_entry(e, {clip})"]
    # infos of a step (per env rows of the (B, 5, N), (B, OUT_I_ROWS, N), (B, 2 + N) outputs and the episode totals)
    inf = ["@cfunc(SIG, cache=True)", "def infos(pp, unused1, unused2, unused3, unused4):",
           "    P = carray(i64ptr(pp), (7,))", f"    fire = carray(u8ptr(P[0]), ({N * CH},))",
           f"    eff = carray({ptr}(P[1]), ({N * CH},))", f"    of = carray(f64ptr(P[2]), ({CH * 5 * N},))",
           f"    oi = carray(i64ptr(P[3]), ({CH * OUT_I_ROWS * N},))", f"    ob = carray(u8ptr(P[4]), ({CH * (2 + N)},))",
           f"    tu = carray(i64ptr(P[5]), ({CH * N},))", f"    tm = carray(i64ptr(P[6]), ({CH * N},))",
           f"    for j in range({CH}):",
           f"        bf, bi, bb, bt = j * {5 * N}, j * {OUT_I_ROWS * N}, j * {2 + N}, j * {N}"]
    inf += [f"        f{i} = np.int64(fire[{i * CH} + j] != 0)" for i in range(N)]
    for i in range(N):
        nb = [a for a in range(N) if spec.neighbours[a * N + i] != 0]
        inf += _chain("sent", "np.int64(0)", [f"reward_law.sent_to(f{a}, {spec.neighbours[a * N + i]})" for a in nb],
                      "        ")
        inf += [f"        rec = reward_law.received(f{i}, {spec.in_degree[i]})",
                "        msg = reward_law.messages(sent, rec)",
                f"        of[bf + {N + i}] = eff[{i * CH} + j]", f"        oi[bi + {i}] = f{i}",
                f"        oi[bi + {N + i}] = sent", f"        oi[bi + {2 * N + i}] = rec",
                f"        oi[bi + {3 * N + i}] = msg", f"        u = tu[bt + {i}] + f{i}",
                f"        v = tm[bt + {i}] + msg", f"        tu[bt + {i}] = u", f"        tm[bt + {i}] = v",
                f"        oi[bi + {4 * N + i}] = u", f"        oi[bi + {5 * N + i}] = v",
                f"        ob[bb + {2 + i}] = f{i}"]
    rew = ["@cfunc(SIG, cache=True)", "def rewards(pp, unused1, unused2, unused3, unused4):",
           "    P = carray(i64ptr(pp), (7,))", f"    c1 = carray({ptr}(P[0]), ({N * CH},))",
           f"    c2 = carray({ptr}(P[1]), ({N * CH},))", f"    of = carray(f64ptr(P[2]), ({CH * 5 * N},))",
           f"    oi = carray(i64ptr(P[3]), ({CH * OUT_I_ROWS * N},))", f"    oe = carray(f64ptr(P[4]), ({CH * 2},))",
           "    w = carray(f64ptr(P[5]), (3,))  # the reward weights w_y, w_c, w_u (run-time values)",
           "    wy, wc, wu = w[0], w[1], w[2]", f"    alive = carray(u8ptr(P[6]), ({CH},))",
           f"    for j in range({CH}):", f"        bf, bi = j * {5 * N}, j * {OUT_I_ROWS * N}", "        tot = 0.0"]
    for i in range(N):
        rew += [f"        tr = c1[{i * CH} + j] + c2[{i * CH} + j]", f"        of[bf + {2 * N + i}] = tr",
                f"        rw = reward_law.reward(wy, wc, wu, tr, reward_law.messages(oi[bi + {N + i}], "
                f"oi[bi + {2 * N + i}]), of[bf + {N + i}])",
                "        rw = reward_law.client_reward(rw, alive[j] == 0)",
                f"        of[bf + {i}] = rw", "        tot += rw"]
    if spec.team:
        rew += [f"        of[bf + {i}] = tot" for i in range(N)]
    rew.append("        oe[j * 2] = tot")
    bodies = {"substep": _substep_source(spec), "post_substep": post, "y_and_w": yw, "quad_w": qw,
              "impulse": imp, "observe_ye": err, "infos": inf, "rewards": rew}
    return {name: "\n".join(head + bodies[name]) + "\n" for name in FUNCTIONS}


def _substep_source(spec: LaneSpec) -> list[str]:
    """``substep(S, Nl, wb, acc, big)``: the nonlinearity terms and one Euler-Maruyama (Milstein) step of
    (03)/(05) as in :func:`~petic_env.engines.rows.nonlinear_rows` + ``sde_ell2``/``sde_csr``; ``big[0]``
    counts the arguments beyond their kind's fast range (the caller then redoes the sub-step with the row
    helpers, which evaluate those exactly)."""
    L = _lit
    CH, D, ptr = spec.chunk, spec.D, "f64ptr"
    n_noise = max(spec.noise_index) + 1 if spec.noise_index else 1
    out = ["@cfunc(SIG, cache=True)", "def substep(pS, pN, pw, pa, pb):",
           f"    S = carray({ptr}(pS), ({D * CH},))", f"    Nl = carray({ptr}(pN), ({D * CH},))",
           f"    wb = carray({ptr}(pw), ({n_noise * CH},))", f"    acc = carray({ptr}(pa), ({CH},))",
           "    big = carray(i64ptr(pb), (1,))", "    nbig = 0"]
    out.append(f"    for j in range({CH}):")
    out += [f"        x{d} = S[{d * CH} + j]" for d in range(D)]
    out += [f"        w{w} = wb[{w * CH} + j]" for w in range(n_noise)]
    out.append(f"        a = {L(0.0)}")
    for t, (xi, c, a, w) in enumerate(zip(spec.term_in, spec.term_code, spec.term_amp, spec.term_rate, strict=True)):
        fmax = nl_law.ELEMENTWISE[c].fast_max
        out.append(f"        v{t} = {L(w)} * x{xi}")
        if math.isfinite(fmax):
            out.append(f"        nbig += not (abs(v{t}) <= {fmax!r})")
        out.append(f"        f{t} = {L(a)} * fast{c}(v{t})")
    n_terms, dt = len(spec.term_in), L(spec.dt)
    for d in range(D):
        f = f"f{spec.fidx[d]}" if spec.fidx[d] < n_terms else L(0.0)
        w = f"w{spec.noise_index[d]}"
        if spec.ell:
            c0, c1 = spec.step_cols[2 * d], spec.step_cols[2 * d + 1]
            ax = f"({L(spec.ca[2 * d])} * x{c0} + {L(spec.ca[2 * d + 1])} * x{c1})"
            gx = f"({L(spec.cg[2 * d])} * x{c0} + {L(spec.cg[2 * d + 1])} * x{c1})"
            hx = f"({L(spec.ch[2 * d])} * x{c0} + {L(spec.ch[2 * d + 1])} * x{c1})"
            if spec.milstein:
                out.append(f"        n{d} = sde.milstein(x{d}, {ax} + {f}, {gx}, {hx}, {w}, {dt})")
            else:
                out.append(f"        n{d} = sde.euler_maruyama(x{d}, {ax} + {f}, {gx}, {w}, {dt})")
        else:
            p0, p1 = spec.step_ptr[d], spec.step_ptr[d + 1]
            cs = spec.step_cols
            for r, cv in (("r1", spec.ca), ("r2", spec.cg), ("r3", spec.ch)):
                out += _chain(r, L(0.0), [f"{L(cv[p])} * x{cs[p]}" for p in range(p0, p1)], "        ")
            if spec.milstein:
                out.append(f"        n{d} = sde.milstein(x{d}, r1 + {f}, r2, r3, {w}, {dt})")
            else:
                out.append(f"        n{d} = sde.euler_maruyama(x{d}, r1 + {f}, r2, {w}, {dt})")
        out.append(f"        Nl[{d * CH} + j] = n{d}")
        out.append(f"        a = a + abs(n{d})")  # acc[j] += abs(v) in the row helper
    out.append("        acc[j] = a")
    out.append("    big[0] = nbig")
    return out


@dataclass(frozen=True)
class FusedLanes:
    """The compiled lane functions of one :class:`LaneSpec` and their addresses (for :func:`call_lanes`)."""

    spec: LaneSpec
    paths: dict[str, Path]
    post_substep: Any
    y_and_w: Any
    quad_w: Any
    impulse: Any
    observe_ye: Any
    infos: Any
    rewards: Any
    substep: Any

    @property
    def addresses(self) -> tuple[int, ...]:
        return (self.post_substep.address, self.y_and_w.address, self.quad_w.address, self.impulse.address,
                self.observe_ye.address, self.infos.address, self.rewards.address, self.substep.address)


_LOADED: dict[str, tuple[Any, Path]] = {}


def cache_dir() -> Path:
    """Where generated sources (and numba's cache of them) live."""
    env = os.environ.get("PETIC_ENV_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "petic_env"


_FALLBACK_DIR: Path | None = None


def _writable_dir() -> Path:
    """``cache_dir()/fused``, or (not writable) a private temporary directory of this process."""
    global _FALLBACK_DIR
    d = cache_dir().expanduser().absolute() / "fused"
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=d, prefix=".probe")
        os.close(fd)
        os.unlink(probe)
        return d
    except OSError:
        if _FALLBACK_DIR is None:  # mkdtemp: unique and private (0700), so nobody else can plant files there
            _FALLBACK_DIR = Path(tempfile.mkdtemp(prefix="petic_env_fused_"))
        return _FALLBACK_DIR


def build(spec: LaneSpec) -> FusedLanes | None:
    """Generate, write and compile the lane functions for ``spec`` (each memoised by its own source);
    ``None`` without numba."""
    if call_lanes is None:  # pragma: no cover
        return None
    funcs, paths = {}, {}
    for fname, src in generate_sources(spec).items():
        funcs[fname], paths[fname] = _load(fname, src)
    return FusedLanes(spec, paths, **funcs)


def _load(fname: str, src: str) -> tuple[Any, Path]:
    """The compiled function ``fname`` of the module ``src`` (written to the cache directory once)."""
    key = hashlib.sha1(src.encode(), usedforsecurity=False).hexdigest()[:16]
    if key in _LOADED:
        return _LOADED[key]
    path = _writable_dir() / f"{fname}_{key}.py"
    if not path.exists() or path.read_text() != src:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{fname}_", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(src)
        os.replace(tmp, path)  # atomic: concurrent writers write the same text
    name = f"petic_env_fused_{fname}_{key}"
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module
    try:
        module_spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    _LOADED[key] = (getattr(module, fname), path)
    return _LOADED[key]
