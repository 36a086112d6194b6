"""Winograd 3x3 convolutions equal the direct convolution (values and gradients); dispatch rules."""

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from ssd_jax.models.layers import ResnetBlock2D, conv
from ssd_jax.ops import conv_dispatch, winograd

pytestmark = pytest.mark.core


def direct(x, k):
    return lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))


def rel(a, b):
    return float(jnp.abs(a - b).max() / jnp.abs(b).max())


# Jitted: run eagerly, the unrolled transforms dispatch (and compile) op by op.
wconv = jax.jit(winograd.winograd_conv3x3, static_argnums=2)
wconv_f4 = jax.jit(winograd.winograd_conv3x3_f4)


def compiled_hlo(fn, *shapes) -> str:
    """The optimised HLO text of ``fn`` compiled for float32 ``shapes``."""
    return jax.jit(fn).lower(*[jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]).compile().as_text()


# Reading the optimised HLO text: its computations, their instructions, the data flow between them.
_NAME = r"%[\w.\-]+"


def _balanced(text: str, start: int) -> int:
    """The index just past the parenthesis that closes the one at ``text[start]``."""
    depth = 0
    for i in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        if depth == 0:
            return i + 1
    raise ValueError(f"unbalanced: {text}")


def _instruction(line: str) -> dict:
    """One HLO instruction line: its name, shape, opcode, operands (names), the computations it
    calls (``calls``, ``to_apply``, ``body``, ``condition``), its ``body``, and a parameter's number or a
    get-tuple-element's index."""
    root, name, rest = re.match(rf"\s*(ROOT )?({_NAME}) = (.*)$", line).groups()
    end = _balanced(rest, 0) if rest.startswith("(") else rest.index(" ")  # a tuple shape has spaces
    shape, rest = rest[:end], rest[end:].lstrip()
    opcode = re.match(r"[\w\-]+", rest).group(0)
    close = _balanced(rest, len(opcode))
    operands, attrs = rest[len(opcode):close], rest[close:].split(", metadata=")[0]
    index, body = re.search(r"index=(\d+)", attrs), re.search(rf"body=({_NAME})", attrs)
    return {"root": bool(root), "name": name, "shape": shape, "opcode": opcode,
            "operands": re.findall(_NAME, operands),
            "calls": re.findall(rf"(?:calls|to_apply|body|condition)=({_NAME})", attrs),
            "body": body and body.group(1),
            "number": int(operands.strip("()")) if opcode == "parameter" else None,
            "index": int(index.group(1)) if index else None}


def _computations(hlo: str) -> dict[str, list[dict]]:
    """The optimised HLO's computations by name (``ENTRY`` for the entry), each its instructions."""
    out, name = {}, None
    for line in hlo.splitlines():
        head = re.match(rf"(ENTRY )?({_NAME}) .*\{{$", line)
        if head:
            name = "ENTRY" if head.group(1) else head.group(2)
            out[name] = []
        elif line.startswith("}"):
            name = None
        elif name and " = " in line:
            out[name].append(_instruction(line))
    return out


def _elements(shape: str) -> int:
    return int(np.prod([int(d) for d in re.match(r"\w+\[([\d,]*)\]", shape).group(1).split(",") if d]))


@pytest.mark.parametrize("m,bound", [(2, 5e-6), (4, 5e-5)])
@pytest.mark.parametrize("shape,cout", [((1, 7, 5, 8), 16), ((2, 16, 16, 32), 24), ((1, 9, 13, 64), 64)])
def test_winograd_equals_direct_conv(m, bound, shape, cout):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, shape[-1], cout)) / np.sqrt(9 * shape[-1]), jnp.float32)
    y = wconv(x, k, m)
    assert y.shape == (*shape[:3], cout)
    assert rel(y, direct(x, k)) < bound
    # Gradients with respect to the input and the kernel, through the transforms.
    w = jnp.asarray(rng.standard_normal((*shape[:3], cout)), jnp.float32)
    gx, gk = jax.jit(jax.grad(lambda a, b: jnp.sum(winograd.winograd_conv3x3(a, b, m) * w), (0, 1)))(x, k)
    rx, rk = jax.grad(lambda a, b: jnp.sum(direct(a, b) * w), (0, 1))(x, k)
    assert rel(gx, rx) < bound and rel(gk, rk) < bound


def test_a_wrong_transform_is_caught():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((1, 8, 8, 8)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, 8, 8)), jnp.float32)
    flipped = k[::-1, ::-1]  # correlation vs convolution: the classic mistake
    assert rel(wconv(x, flipped, 4), direct(x, k)) > 0.1


def test_dispatch_through_the_flax_conv_keeps_params_and_falls_back():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.standard_normal((1, 32, 32, 64)), jnp.float32)
    layer = conv(64, 3, name="conv1")
    params = layer.init(jax.random.PRNGKey(0), x)
    assert set(params["params"]) == {"kernel", "bias"} and params["params"]["kernel"].shape == (3, 3, 64, 64)
    ref = conv(64, 3, name="conv1", algorithm="direct").apply(params, x)
    np.testing.assert_array_equal(ref, direct(x, params["params"]["kernel"]) + params["params"]["bias"])
    for alg in ("winograd2", "winograd4", "auto"):  # auto on CPU: 64 channels at 32x32 qualify
        y = conv(64, 3, name="conv1", algorithm=alg).apply(params, x)
        assert 0 < rel(y, ref) < 5e-5, alg
    # Not eligible -> exactly the direct conv: bf16, stride 2, and small convs under auto.
    xb = x.astype(jnp.bfloat16)
    want = conv(64, 3, dtype=jnp.bfloat16, name="c", algorithm="direct").apply(params, xb)
    np.testing.assert_array_equal(conv(64, 3, dtype=jnp.bfloat16, name="c", algorithm="winograd4").apply(params, xb), want)
    p2 = conv(8, 3, stride=2).init(jax.random.PRNGKey(1), x)
    np.testing.assert_array_equal(conv(8, 3, stride=2, algorithm="winograd4").apply(p2, x),
                                  conv(8, 3, stride=2, algorithm="direct").apply(p2, x))
    small = x[:, :8, :8, :16]
    p3 = conv(16, 3).init(jax.random.PRNGKey(2), small)
    np.testing.assert_array_equal(conv(16, 3, algorithm="auto").apply(p3, small),  # auto: 8x8x16 stays direct
                                  conv(16, 3, algorithm="direct").apply(p3, small))
    with pytest.raises(ValueError, match="conv algorithm"):
        conv_dispatch.set_conv_algorithm("fft")
    with pytest.raises(ValueError, match="conv algorithm"):
        conv(16, 3, algorithm="fft")


def test_auto_on_cpu_takes_f4_from_48_tiles():
    """``auto`` on CPU: F4 on maps of at least 48 4x4 tiles (32x24, a 256x192 image's first latent
    level: 8 x 6 tiles) with >= 64 channels; 16x12 (12 tiles) and 32x20 (40 tiles) at >= 256
    channels go to im2col, and with fewer channels to the direct conv."""
    def algorithm_taken(h, w, c):
        x = jax.ShapeDtypeStruct((1, h, w, c), jnp.float32)
        layer = conv(8, 3, algorithm="auto")
        params = jax.eval_shape(layer.init, jax.random.PRNGKey(0), x)
        jaxpr = str(jax.make_jaxpr(layer.apply)(params, x))
        ops = {op: op in jaxpr for op in ("custom_vjp_call", "concatenate", "dot_general", "conv_general_dilated")}
        if ops["custom_vjp_call"] and not ops["conv_general_dilated"]:
            return "winograd"
        if ops["concatenate"] and ops["dot_general"] and not ops["conv_general_dilated"]:
            return "im2col"
        if ops["conv_general_dilated"] and not ops["dot_general"]:
            return "direct"
        return f"unexpected: {ops}"

    assert (conv_dispatch.WINOGRAD_MIN_CHANNELS, conv_dispatch.WINOGRAD_MIN_TILES) == (64, 48)
    assert algorithm_taken(32, 24, 320) == algorithm_taken(24, 32, 320) == "winograd"  # 8 x 6 tiles
    assert algorithm_taken(29, 21, 256) == algorithm_taken(32, 24, 64) == "winograd"  # partial tiles; 64 channels
    assert algorithm_taken(16, 12, 640) == algorithm_taken(32, 20, 320) == "im2col"  # 12 and 40 tiles
    assert algorithm_taken(32, 20, 128) == algorithm_taken(32, 24, 32) == "direct"  # 40 tiles; too few channels


def test_a_built_model_keeps_its_algorithm():
    """The algorithm is a field of the model, fixed when it is built: the default changed later
    (set_conv_algorithm, a scope) does not reach a model already built, traced or not."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((1, 32, 32, 64)), jnp.float32)
    with conv_dispatch.conv_algorithm_scope("direct"):
        layer = conv(64, 3)
        block = ResnetBlock2D(64, 8, 1e-6)
    assert block.conv_algorithm == "direct"
    params = layer.init(jax.random.PRNGKey(0), x)
    bparams = block.init(jax.random.PRNGKey(1), x)
    want = direct(x, params["params"]["kernel"]) + params["params"]["bias"]
    fn = jax.jit(lambda p, b: (layer.apply(p, x), block.apply(b, x)))
    y, by = fn(params, bparams)
    with conv_dispatch.conv_algorithm_scope("winograd4"):
        y2, by2 = fn(params, bparams)  # cached trace
        y3, by3 = jax.jit(lambda p, b: (layer.apply(p, x), block.apply(b, x)))(params, bparams)  # a new trace
    for got in (y, y2, y3):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(by, by3)
    jaxpr = str(jax.make_jaxpr(lambda b: ResnetBlock2D(64, 8, 1e-6, conv_algorithm="winograd4").apply(b, x))(bparams))
    assert "conv_general_dilated" not in jaxpr  # both 3x3 convs on Winograd


@pytest.mark.parametrize("shape", [(1, 12, 10, 16), (2, 7, 9, 16)])  # even and odd sizes (partial tiles)
def test_f4_forward_and_gradient(shape):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, 16, 8)) / 12, jnp.float32)
    np.testing.assert_array_equal(wconv_f4(x, k), wconv(x, k, 4))
    w = jnp.asarray(rng.standard_normal((*shape[:3], 8)), jnp.float32)
    got = jax.jit(jax.grad(lambda a, b: jnp.sum(winograd.winograd_conv3x3_f4(a, b) * w), (0, 1)))(x, k)
    want = jax.grad(lambda a, b: jnp.sum(direct(a, b) * w), (0, 1))(x, k)
    assert all(rel(g, r) < 5e-6 for g, r in zip(got, want))


@pytest.mark.parametrize("m", [2, 4])
def test_written_out_vjp_equals_autodiff(m):
    """``winograd_conv3x3_vjp`` (the F4 path's backward) against autodiff of the same transforms."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.standard_normal((2, 11, 6, 8)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, 8, 4)) / 9, jnp.float32)
    dy = jnp.asarray(rng.standard_normal((2, 11, 6, 4)), jnp.float32)
    _, vjp = jax.vjp(lambda a, b: winograd.winograd_conv3x3(a, b, m), x, k)
    written_out = jax.jit(winograd.winograd_conv3x3_vjp, static_argnums=3)
    for got, want in zip(written_out(x, k, dy, m), vjp(dy)):
        assert got.shape == want.shape and rel(got, want) < 1e-5


def _fused_opcodes(comps: dict, inst: dict) -> set[str]:
    """The opcodes ``inst`` runs: its own, or for a fusion those of the computations it fuses."""
    if inst["opcode"] != "fusion":
        return {inst["opcode"]}
    return {op for called in inst["calls"] for i in comps[called] for op in _fused_opcodes(comps, i)}


def _taps_left_apart(hlo: str) -> list[str]:
    """The entry's instructions that sum taps (an add or a subtract, fused or not) without stacking
    them in the same kernel (no concatenate): each leaves a tap of a transform pass in memory."""
    comps = _computations(hlo)
    return [i["name"] for i in comps["ENTRY"]
            if {"add", "subtract"} & _fused_opcodes(comps, i) and "concatenate" not in _fused_opcodes(comps, i)]


def _f4_with_a_sum_per_kernel_tap(x, k):
    """The F4 conv with its kernel transform written as one unrolled sum per output tap,
    ``(G k G^T)[p, q] = sum_ij G[p, i] G[q, j] k[i, j]``, the 36 stacked: XLA:CPU computes each tap
    in a fusion of its own and stacks them in another."""
    g = winograd._MATRICES[4][1]
    taps = [k[i, j] for i in range(3) for j in range(3)]
    transformed = jnp.stack([winograd._combine(np.outer(g[p], g[q]).ravel(), taps) for p in range(6) for q in range(6)])
    return winograd._winograd_from_transformed(x, transformed, 4)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's fusion decisions")
def test_each_transform_pass_is_summed_and_stacked_in_one_kernel_on_cpu():
    """Each 1-D pass of the F4 conv's transforms, forward and backward, is computed whole in one
    kernel: wherever XLA:CPU sums a pass's taps it also stacks them, so no tap is written to memory
    on its own. One fusion per output tap made the HLO several times larger (what loading the
    executable from the persistent cache costs) and the conv slower. The negative control, a
    kernel transform summed tap by tap, must be caught."""
    shapes = ((1, 64, 64, 64), (3, 3, 64, 64))
    assert _taps_left_apart(compiled_hlo(winograd.winograd_conv3x3_f4, *shapes)) == []

    def loss(x, k):
        return jnp.sum(jnp.square(winograd.winograd_conv3x3_f4(x, k)))

    assert _taps_left_apart(compiled_hlo(jax.grad(loss, (0, 1)), *shapes)) == []
    assert _taps_left_apart(compiled_hlo(_f4_with_a_sum_per_kernel_tap, *shapes))  # the negative control


# Ops that only move, relayout, slice, broadcast or stack data; every other op computes.
_MOVES = frozenset({"parameter", "constant", "iota", "get-tuple-element", "tuple", "opt-barrier", "bitcast",
                    "copy", "reshape", "transpose", "slice", "broadcast", "concatenate"})


def _join(values) -> tuple[frozenset, bool]:
    """A value's ``(sources, computed)``: the entry parameters (or loop-varying state) it derives
    from, and whether any op on the way computed; a tuple's, joined over its elements."""
    sources, computed = frozenset(), False
    for v in values:
        s, c = _join(v) if isinstance(v, list) else v
        sources, computed = sources | s, computed or c
    return sources, computed


def _weights_alone_work(hlo: str, weight_shape: str) -> tuple[set, list, list]:
    """Data flow from the entry's parameters of ``weight_shape`` (e.g. ``f32[3,3,64,64]``), the
    weights: ``(weights, in_loop, carried)``. ``in_loop``: ``(instruction, sources)`` for every op
    inside a while loop (its body, and what the body calls and fuses, at any depth) that computes
    from the weights alone, i.e. loop-invariant work on them; nothing else is counted. ``carried``:
    ``(sources, computed, elements)`` of each value the entry's loops take in."""
    comps = _computations(hlo)
    entry = comps["ENTRY"]
    weights = {i["name"] for i in entry if i["opcode"] == "parameter" and i["shape"].startswith(weight_shape + "{")}
    in_loop, carried = [], []

    def run(name, args, depth):
        values = {}
        for inst in comps[name]:
            op, ops = inst["opcode"], [values[o] for o in inst["operands"]]
            if op == "parameter":
                v = args[inst["number"]]
            elif op == "tuple":
                v = ops
            elif op == "get-tuple-element":
                v = ops[0][inst["index"]] if isinstance(ops[0], list) else ops[0]
            elif op in ("opt-barrier", "bitcast", "copy"):
                v = ops[0]
            elif op in ("fusion", "call"):
                v = run(inst["calls"][0], ops, depth)
            elif op == "while":
                v = loop(inst, ops[0], depth)
            else:
                sources, computed = _join(ops)
                computes = op not in _MOVES
                if computes and depth and sources and sources <= weights:
                    in_loop.append((f"{name}/{inst['name']}", sources))
                v = (sources, computed or computes)
            values[inst["name"]] = v
        return values[next(i["name"] for i in comps[name] if i["root"])]

    def loop(inst, init, depth):
        body = {i["name"]: i for i in comps[inst["body"]]}
        root = next(i for i in body.values() if i["root"])
        state = next(i["name"] for i in body.values() if i["opcode"] == "parameter")

        def goes_round_unchanged(k):
            src = body.get(root["operands"][k]) if root["opcode"] == "tuple" else None
            return bool(src) and src["opcode"] == "get-tuple-element" and src["operands"] == [state] and src["index"] == k

        def varying(v, k):
            sources, computed = _join([v])
            return sources | {f"{inst['name']}[{k}]"}, computed

        if not isinstance(init, list):
            init = [init]
        inside = [v if goes_round_unchanged(k) else varying(v, k) for k, v in enumerate(init)]
        if depth == 0:
            shapes = re.findall(r"\w+\[[\d,]*\]", inst["shape"])
            carried.extend((*_join([v]), _elements(s)) for v, s in zip(init, shapes))
        run(inst["body"], [inside], depth + 1)
        return inside

    run("ENTRY", [(frozenset({i["name"]}), False) for i in sorted(
        (i for i in entry if i["opcode"] == "parameter"), key=lambda i: i["number"])], 0)
    return weights, in_loop, carried


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's loop-invariant code motion")
def test_kernel_transforms_are_computed_once_before_a_loop_over_fixed_weights():
    """Marigold-DC's guided loop back-propagates through fixed weights at every step: a block's
    F4 kernel transforms depend on the weights alone, so XLA computes them before the loop, for
    the forward and the backward (which keeps the forward's), and none inside it.

    Read from the optimised HLO's data flow, not its fusions: nothing inside the loop computes
    from the kernels alone, and the loop takes in each kernel's transform, ``[36, Cin, Cout]``,
    computed before it. The negative control, the same block rematerialised (its backward
    recomputes the transforms behind an optimisation barrier at every step), must be caught."""
    x = jax.ShapeDtypeStruct((1, 16, 16, 64), jnp.float32)
    block = ResnetBlock2D(64, 8, 1e-6, conv_algorithm="winograd4")
    params = jax.eval_shape(block.init, jax.random.PRNGKey(0), x)

    def weights_alone_work(apply):
        def steps(p, x0, n):  # a traced step count: a while loop, which XLA cannot unroll
            grad = jax.grad(lambda x: jnp.sum(jnp.square(apply(p, x))))
            return lax.fori_loop(0, n, lambda i, x: x - 1e-3 * grad(x), x0)

        hlo = jax.jit(steps).lower(params, x, jax.ShapeDtypeStruct((), jnp.int32)).compile().as_text()
        return _weights_alone_work(hlo, "f32[3,3,64,64]")

    kernels, in_loop, carried = weights_alone_work(block.apply)
    assert len(kernels) == 2 and in_loop == [], in_loop  # conv1's and conv2's kernels
    for kernel in kernels:
        assert any(sources == {kernel} and computed and elements == 36 * 64 * 64
                   for sources, computed, elements in carried), (kernel, carried)
    _, recomputed, _ = weights_alone_work(jax.checkpoint(block.apply))
    assert set().union(*(sources for _, sources in recomputed)) == kernels, recomputed


def test_pointwise_conv_is_a_matmul_with_the_direct_gradient():
    """1x1 convs (shortcuts, fusion convs) take the matmul path on CPU: same values and gradients
    as ``lax.conv``; ``direct`` keeps ``lax.conv`` itself."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.standard_normal((2, 12, 10, 48)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((2, 12, 10, 24)), jnp.float32)
    layer = conv(24, 1)
    params = layer.init(jax.random.PRNGKey(3), x)
    kernel, bias = params["params"]["kernel"], params["params"]["bias"]
    ref = lax.conv_general_dilated(x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias
    for alg in ("auto", "winograd4"):
        la = conv(24, 1, algorithm=alg)
        jaxpr = str(jax.make_jaxpr(lambda p: la.apply(p, x))(params))
        assert "dot_general" in jaxpr and "conv_general_dilated" not in jaxpr, alg
        assert rel(la.apply(params, x), ref) < 1e-6, alg
        got = jax.grad(lambda p: jnp.sum(la.apply(p, x) * w))(params)["params"]["kernel"]
        want = jax.grad(lambda k: jnp.sum(lax.conv_general_dilated(
            x, k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")) * w))(kernel)
        assert got.shape == kernel.shape and rel(got, want) < 1e-5, alg
    ld = conv(24, 1, algorithm="direct")
    assert "conv_general_dilated" in str(jax.make_jaxpr(lambda p: ld.apply(p, x))(params))
    np.testing.assert_array_equal(ld.apply(params, x), ref)
    # a Flax 1x1 conv with its default "SAME" padding (D_C's fusion convs) goes the same way
    fusion = nn.Conv(8, (1, 1), conv_general_dilated_cls=conv_dispatch.dispatch_class("auto"))
    pf = fusion.init(jax.random.PRNGKey(4), x)
    assert "dot_general" in str(jax.make_jaxpr(lambda p: fusion.apply(p, x))(pf))
