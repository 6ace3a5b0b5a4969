"""The policy as one self-contained C99 source file (:func:`export_c`)."""
from __future__ import annotations

import re

import numpy as np

from ._program import Program, check_path, program_of, write_bytes

__all__ = ["export_c"]

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_PER_LINE = 4  # hex floats per table line (each up to 24 characters)


def _hex(v: float) -> str:
    # a hexadecimal constant is exact by the C99 standard (a decimal one is only required to land on one of the
    # two nearest doubles), so the compiled tables hold the forest's bits whatever the compiler
    return float(v).hex()


def _table(ctype: str, name: str, values, fmt, per_line: int) -> str:
    items = [fmt(v) for v in values]
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    body = ",\n    ".join(lines)
    return f"static const {ctype} {name}[{len(items)}] = {{\n    {body}\n}};\n"


def _header(p: Program, prefix: str, P: str) -> str:
    names = "" if p.feature_names is None else "\n * features: " + ", ".join(
        f"x[{i}] = {s}" for i, s in enumerate(p.feature_names))
    actions = "" if p.action_names is None else "\n * actions: " + ", ".join(
        f"{i} = {s}" for i, s in enumerate(p.action_names))
    return f"""/*
 * A Q-BSP tree policy, exported by qbsp-rl {p.version} (qbsp_rl.deploy.export_c).
 * {p.n_features} state features, {p.n_actions} actions, {p.n_trees} trees, {p.left.shape[0]} nodes, \
{p.n_directions} derived features.{names}{actions}
 *
 *   int  {prefix}_act(const double *x);                 greedy action (ties: the lowest index), -1 if an
 *                                                      entry of x is NaN or infinite
 *   void {prefix}_q_values(const double *x, double *q); the {p.n_actions} Q-estimates (all NaN for such an x)
 *
 * x holds {P}_N_FEATURES doubles, q {P}_N_ACTIONS. No allocation, no libm, no mutable state: both functions
 * are reentrant. Every float operation is the one qbsp-rl's kernels perform, in the same order, on IEEE
 * doubles, so the results are the forest's bit for bit: contraction into fused multiply-adds is switched off
 * below, and a build that would evaluate doubles in extended precision (x87 without SSE2) or with
 * -ffast-math stops with an error instead of answering differently.
 */
"""


def export_c(forest, path=None, *, prefix: str = "qbsp") -> str:
    """The policy as one self-contained C99 source file.

    It defines ``int <prefix>_act(const double *x)`` and ``void <prefix>_q_values(const double *x, double *q)``
    over constant tables (hexadecimal float constants, so the forest's values are exact) and compiles with
    ``cc -std=c99 -Wall -Werror -c``. It needs no allocation, no libm and no mutable globals. ``act`` returns
    ``-1`` for a state with a NaN or infinite entry, and ``q_values`` then writes NaN.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    path : str or path-like, optional
        Also write the source there (atomically).
    prefix : str, default "qbsp"
        A C identifier that starts every name the file defines (``<prefix>_act``, ``<PREFIX>_N_FEATURES``),
        so two policies can live in one program.

    Returns
    -------
    str
        The C source.

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...     f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.5, 0, 0], value=[[0, 0], [1, 0], [0, 1]],
    ...     bias=[0, 0], n_samples=np.ones(3), sse=np.zeros(3), lo=[0.0], scale=[1.0])
    >>> src = export_c(flat, prefix="cartpole")
    >>> "int cartpole_act(const double *x)" in src and "#define CARTPOLE_N_FEATURES 1" in src
    True
    """
    if not isinstance(prefix, str) or not _IDENT.match(prefix):
        raise ValueError(f"'prefix' must be a C identifier (letters, digits, underscores; not a digit first). "
                         f"Got {prefix!r} instead.")
    path = check_path(path)
    p = program_of(forest)
    text = _source(p, prefix)
    if path is not None:
        write_bytes(path, text.encode("utf-8"))
    return text


def _source(p: Program, prefix: str) -> str:
    P = prefix.upper()
    d, m, k, nc = p.n_features, p.n_actions, p.n_directions, p.n_cut_features
    idx = lambda v: str(int(v))  # noqa: E731
    out = [_header(p, prefix, P), """#if defined(__GNUC__) && !defined(__clang__)
/* GCC does not implement the standard pragma below (and warns about it); this is its equivalent, restored at
 * the end of the file so that a program that #includes it keeps its own options */
#pragma GCC push_options
#pragma GCC optimize ("fp-contract=off")
#else
#pragma STDC FP_CONTRACT OFF
#endif

#include <float.h>
#include <stdint.h>

#if !defined(FLT_EVAL_METHOD) || (FLT_EVAL_METHOD != 0 && FLT_EVAL_METHOD != 1)
#error "this policy needs doubles evaluated as doubles (FLT_EVAL_METHOD 0 or 1), e.g. SSE2 rather than x87"
#endif
#if defined(__FAST_MATH__)
#error "this policy must not be compiled with -ffast-math: it would reorder the sums the forest defines"
#endif
""", f"""
#define {P}_N_FEATURES {d}
#define {P}_N_ACTIONS {m}

int {prefix}_act(const double *x);
void {prefix}_q_values(const double *x, double *q);

/* node k: internal iff left[k] >= 0; then x goes to left[k] if w1[k]*c[f1[k]] + w2[k]*c[f2[k]] < b[k], else to
 * left[k] + 1 (c: the state, then its derived features). A leaf has left[k] = -(s + 1), its Q-row leaf_q[s]. */
"""]
    out.append(_table("int_least32_t", f"{prefix}_left_", p.left, idx, 12))
    out.append(_table("int_least32_t", f"{prefix}_f1_", p.f1, idx, 16))
    out.append(_table("int_least32_t", f"{prefix}_f2_", p.f2, idx, 16))
    out.append(_table("double", f"{prefix}_w1_", p.w1, _hex, _PER_LINE))
    out.append(_table("double", f"{prefix}_w2_", p.w2, _hex, _PER_LINE))
    out.append(_table("double", f"{prefix}_b_", p.b, _hex, _PER_LINE))
    out.append(_table("double", f"{prefix}_leaf_q_", p.leaf_value.ravel(), _hex, m if m <= 6 else _PER_LINE))
    out.append(_table("double", f"{prefix}_bias_", p.bias, _hex, _PER_LINE))
    out.append(_table("int_least32_t", f"{prefix}_root_", p.roots, idx, 12))
    n_act = int(p.act_trees.shape[0])
    if n_act:
        out.append(f"/* the trees act sums: those whose rows differ across actions (a constant row cannot change "
                   f"the argmax) */\n")
        out.append(_table("int_least32_t", f"{prefix}_act_tree_", p.act_trees, idx, 16))
    if k:
        out.append(f"/* derived feature i = D[i][0]*x[0] + D[i][1]*x[1] + ..., summed left to right */\n")
        out.append(_table("double", f"{prefix}_dir_", p.directions.ravel(), _hex, _PER_LINE))
    derived = "" if not k else f"""
    for (i = 0; i < {k}; ++i) {{
        double z = 0.0;
        for (j = 0; j < {d}; ++j) z += {prefix}_dir_[i * {d} + j] * x[j];
        c[{d} + i] = z;
    }}"""
    decl = "int i, j;" if k else "int j;"
    out.append(f"""
/* c = [x, derived features]; 0 if an entry of x is NaN or infinite (then *bad is that entry minus itself: NaN) */
static int {prefix}_features_(const double *x, double *c, double *bad)
{{
    {decl}
    for (j = 0; j < {d}; ++j) {{
        if (!(x[j] >= -DBL_MAX && x[j] <= DBL_MAX)) {{
            *bad = x[j] - x[j];
            return 0;
        }}
        c[j] = x[j];
    }}{derived}
    return 1;
}}

/* the leaf slot tree t sends c to */
static long {prefix}_leaf_(const double *c, int t)
{{
    long n = {prefix}_root_[t];
    while ({prefix}_left_[n] >= 0) {{
        double v = {prefix}_w1_[n] * c[{prefix}_f1_[n]];
        v = v + {prefix}_w2_[n] * c[{prefix}_f2_[n]];
        n = {prefix}_left_[n] + (v >= {prefix}_b_[n] ? 1 : 0);
    }}
    return -(long){prefix}_left_[n] - 1;
}}

void {prefix}_q_values(const double *x, double *q)
{{
    double c[{nc}], bad = 0.0;
    int t, a;
    if (!{prefix}_features_(x, c, &bad)) {{
        for (a = 0; a < {m}; ++a) q[a] = bad;
        return;
    }}
    for (a = 0; a < {m}; ++a) q[a] = {prefix}_bias_[a];
    for (t = 0; t < {p.n_trees}; ++t) {{
        const double *row = {prefix}_leaf_q_ + {m} * {prefix}_leaf_(c, t);
        for (a = 0; a < {m}; ++a) q[a] += row[a];
    }}
}}
""")
    loop = "" if not n_act else f"""
    for (t = 0; t < {n_act}; ++t) {{
        const double *row = {prefix}_leaf_q_ + {m} * {prefix}_leaf_(c, {prefix}_act_tree_[t]);
        for (a = 0; a < {m}; ++a) q[a] += row[a];
    }}"""
    tdecl = "int t, a, best = 0;" if n_act else "int a, best = 0;"
    out.append(f"""
int {prefix}_act(const double *x)
{{
    double c[{nc}], q[{m}], bad = 0.0;
    {tdecl}
    if (!{prefix}_features_(x, c, &bad)) return -1;
    for (a = 0; a < {m}; ++a) q[a] = {prefix}_bias_[a];{loop}
    for (a = 1; a < {m}; ++a)
        if (q[a] > q[best]) best = a;
    return best;
}}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#else
#pragma STDC FP_CONTRACT DEFAULT
#endif
""")
    return "".join(out)
