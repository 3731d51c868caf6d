"""ResNet18 trunk (conv1 .. layer4) with PyTorch-exact padding, NHWC.

Module and variable names follow torchvision (`conv1`, `bn1`, `layer1.0.conv1`,
`layer2.0.downsample.0`, ...) so converted weights map one to one; Flax kernels are HWIO.
Frozen BatchNorm keeps weight, bias and running statistics as `FrozenStat` variables (not
`nnx.Param`): constants in the train step, never updated. `norm="group_norm"` swaps in learnable
GroupNorm for training from scratch (frozen BN at identity statistics can never adapt).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from actjax.model import init
from actjax.model.precision import on_cpu, uses_matmul_conv

BN_EPS = 1e-5  # torchvision FrozenBatchNorm2d


class FrozenStat(nnx.Variable):
    """A non-trainable constant (frozen BatchNorm buffers)."""


class FrozenBatchNorm(nnx.Module):
    def __init__(self, channels: int):
        self.weight = FrozenStat(jnp.ones((channels,), jnp.float32))
        self.bias = FrozenStat(jnp.zeros((channels,), jnp.float32))
        self.running_mean = FrozenStat(jnp.zeros((channels,), jnp.float32))
        self.running_var = FrozenStat(jnp.ones((channels,), jnp.float32))

    def affine(self):
        """(scale, shift) per channel: the frozen statistics as the affine map they are."""
        scale = self.weight[...] * jax.lax.rsqrt(self.running_var[...] + BN_EPS)
        return scale, self.bias[...] - self.running_mean[...] * scale

    def __call__(self, x):
        scale, shift = self.affine()
        return x * scale.astype(x.dtype) + shift.astype(x.dtype)


def _norm(kind: str, channels: int, rngs: nnx.Rngs):
    if kind == "frozen_bn":
        return FrozenBatchNorm(channels)
    if kind == "group_norm":
        # LeRobot's diffusion-policy choice: groups of 16 channels.
        return nnx.GroupNorm(channels, num_groups=channels // 16, epsilon=BN_EPS, rngs=rngs)
    raise ValueError(f"unknown backbone norm {kind!r}; use 'frozen_bn' or 'group_norm'")


def _conv(cin, cout, k, stride, pad, dtype, rngs):
    # torchvision init: kaiming normal, fan_out, ReLU gain.
    return nnx.Conv(
        cin, cout, kernel_size=(k, k), strides=(stride, stride), padding=((pad, pad), (pad, pad)),
        use_bias=False, dtype=dtype, param_dtype=jnp.float32,
        kernel_init=init.kaiming_normal_fan_out(),
        rngs=rngs,
    )


def conv_as_matmuls(x, kernel, stride: int, pad: int, dtype):
    """A torch-padded conv as kh*kw shifted matmuls in `dtype`, accumulated in float32.

    Same result as `nnx.Conv` (up to rounding); on XLA:CPU a bf16 matmul runs on the fast
    library path while a bf16 convolution is upcast to f32 (actjax.model.precision).
    """
    kh, kw, cin, cout = kernel.shape
    n, h, w, _ = x.shape
    ho = (h + 2 * pad - kh) // stride + 1
    wo = (w + 2 * pad - kw) // stride + 1
    xp = jnp.pad(x.astype(dtype), ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    kernel = kernel.astype(dtype)
    out = None
    for i in range(kh):
        for j in range(kw):
            tap = jax.lax.slice(
                xp, (0, i, j, 0), (n, i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, cin),
                (1, stride, stride, 1),
            )
            y = jnp.dot(tap.reshape(-1, cin), kernel[i, j], preferred_element_type=jnp.float32)
            out = y if out is None else out + y
    return out.reshape(n, ho, wo, cout)


def _pool_taps(xp, ho: int, wo: int) -> list:
    """The 9 strided (stride 2) slices of the padded input, one per 3x3 window position, in the
    window's row-major order: tap[i*3 + j][n, r, c] = xp[n, 2r + i, 2c + j]."""
    n, _, _, c = xp.shape
    return [jax.lax.slice(xp, (0, i, j, 0), (n, i + 2 * (ho - 1) + 1, j + 2 * (wo - 1) + 1, c), (1, 2, 2, 1))
            for i in range(3) for j in range(3)]


def _pool_out_size(x) -> tuple[int, int]:
    return (x.shape[1] - 1) // 2 + 1, (x.shape[2] - 1) // 2 + 1


def _neg_inf_pad(x):
    return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)


def max_pool_3x3_s2(x):
    """MaxPool2d(3, stride 2, padding 1) as the max of 9 strided slices of the -inf-padded input.

    Exactly `nnx.max_pool`'s result; XLA:CPU's reduce_window took ~5% of a camera's
    inference time, the fused elementwise maxima a fraction of that.
    """
    out = None
    for tap in _pool_taps(_neg_inf_pad(x), *_pool_out_size(x)):
        out = tap if out is None else jnp.maximum(out, tap)
    return out


def _reduce_window_max_pool(x):
    return nnx.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))


@jax.custom_vjp
def max_pool_3x3_s2_mask_grad(x):
    """`nnx.max_pool` (reduce_window) forward; backward from an equality mask instead of XLA's
    select-and-scatter (the stem's largest backward kernel on the GPU, bench/RESULTS.md).

    The same gradient bit for bit, ties included: like select-and-scatter with XLA's `ge`
    selector, each window sends its cotangent to the first of its maxima in row-major window
    order (a ReLU output has many windows of zeros, so ties are common). The backward is nine
    strided compares and their transposes (interior pads), which XLA fuses.
    """
    return _reduce_window_max_pool(x)


def _mask_grad_fwd(x):
    y = _reduce_window_max_pool(x)
    return y, (x, y)


def _mask_grad_bwd(res, g):
    x, y = res
    ho, wo = y.shape[1:3]

    def taps(x):
        return _pool_taps(_neg_inf_pad(x), ho, wo)

    taken = jnp.zeros(y.shape, bool)
    cotangents = []
    for tap in taps(x):
        first = (tap == y) & ~taken  # the window's first maximum so far
        taken = taken | first
        cotangents.append(jnp.where(first, g, jnp.zeros((), g.dtype)))
    _, taps_vjp = jax.vjp(taps, x)
    return taps_vjp(cotangents)


max_pool_3x3_s2_mask_grad.defvjp(_mask_grad_fwd, _mask_grad_bwd)


def norm_relu_then_pool(x, norm: FrozenBatchNorm, pool):
    """pool(relu(norm(x))) for a max-pool `pool`, with the norm and the ReLU applied after it.

    A frozen BatchNorm followed by ReLU is, per channel, a monotone map: non-decreasing where the
    scale is >= 0, non-increasing where it is < 0. The max over a window commutes with a
    non-decreasing map and becomes the min (-max(-x)) under a non-increasing one, and rounding
    is monotone too, so the output is the same, computed on a quarter of the stem's elements.
    What the backward saves is the full-resolution ReLU/BN gradient pass, its largest
    elementwise kernel. The gradient is the same to rounding (each window's cotangent is scaled
    before overlapping windows sum, not after), except where two window elements round to the
    same normalised value: the pool then routes the cotangent to the first maximum of `x`, not of
    relu(norm(x)), an equally valid subgradient. Measured on an H100, the train step gained
    nothing (bench/RESULTS.md), so ResNet18 does not use it; bench/train_variants.py's pool_first.
    """
    scale, shift = norm.affine()
    flip = jnp.where(scale < 0, -1.0, 1.0).astype(x.dtype)  # ±1: exact
    pooled = flip * pool(flip * x)
    return jax.nn.relu(pooled * scale.astype(x.dtype) + shift.astype(x.dtype))


def conv1_space_to_depth(x, kernel, dtype):
    """torch's conv1 (7x7, stride 2, pad 3) as a VALID 4x4 stride-1 conv of the 2x2 space-to-depth
    image (4x the channels): the same products and sums, a tensor-core friendlier shape than 3
    input channels. The kernel is padded to 8x8 with zero taps; an odd height or width gets one
    more zero row/column, which only those zero taps see."""
    n, h, w, c = x.shape
    xp = jnp.pad(x.astype(dtype), ((0, 0), (3, 3 + h % 2), (3, 3 + w % 2), (0, 0)))
    hp, wp = xp.shape[1] // 2, xp.shape[2] // 2
    xs = xp.reshape(n, hp, 2, wp, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hp, wp, 4 * c)
    k = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))  # 8x8
    ks = k.reshape(4, 2, 4, 2, c, -1).transpose(0, 2, 1, 3, 4, 5).reshape(4, 4, 4 * c, -1).astype(dtype)
    return jax.lax.conv_general_dilated(xs, ks, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))


class BasicBlock(nnx.Module):
    def __init__(self, cin: int, cout: int, stride: int, norm: str, dtype, rngs: nnx.Rngs, matmul_dtype=None):
        self.conv1 = _conv(cin, cout, 3, stride, 1, dtype, rngs)
        self.bn1 = _norm(norm, cout, rngs)
        self.conv2 = _conv(cout, cout, 3, 1, 1, dtype, rngs)
        self.bn2 = _norm(norm, cout, rngs)
        if stride != 1 or cin != cout:
            self.downsample = nnx.List([_conv(cin, cout, 1, stride, 0, dtype, rngs), _norm(norm, cout, rngs)])
        else:
            self.downsample = None
        self.stride = stride
        # None: every conv through nnx.Conv; else wide convs as `matmul_dtype` matmuls.
        self.matmul_dtype = matmul_dtype

    def _conv(self, conv: nnx.Conv, x, stride: int, pad: int):
        if self.matmul_dtype is not None and uses_matmul_conv(conv.kernel.shape[-2]):
            return conv_as_matmuls(x, conv.kernel[...], stride, pad, self.matmul_dtype).astype(x.dtype)
        return conv(x)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self._conv(self.conv1, x, self.stride, 1)))
        y = self.bn2(self._conv(self.conv2, y, 1, 1))
        if self.downsample is not None:
            conv, bn = self.downsample
            x = bn(self._conv(conv, x, self.stride, 0))
        return jax.nn.relu(y + x)


class ResNet18(nnx.Module):
    """(N, H, W, 3) normalised float images -> (N, ceil-ish H/32, W/32, 512) layer4 features."""

    out_channels = 512

    def __init__(self, norm: str = "frozen_bn", dtype=jnp.float32, *, rngs: nnx.Rngs, matmul_dtype=None):
        self.conv1 = _conv(3, 64, 7, 2, 3, dtype, rngs)
        self.bn1 = _norm(norm, 64, rngs)
        widths = (64, 128, 256, 512)
        cin = 64
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            blocks = nnx.List([
                BasicBlock(cin, w, stride, norm, dtype, rngs, matmul_dtype),
                BasicBlock(w, w, 1, norm, dtype, rngs, matmul_dtype),
            ])
            setattr(self, f"layer{i + 1}", blocks)
            cin = w
        self.dtype = dtype

    def __call__(self, x):
        x = self.stem_pooled(x)
        for name in ("layer1", "layer2", "layer3", "layer4"):
            for block in getattr(self, name):
                x = block(x)
        return x

    def stem_pooled(self, x):
        """torchvision's conv1, bn1, ReLU, max-pool."""
        return self.pool(self.stem(x))

    def stem_conv(self, x):
        return self.conv1(x.astype(self.dtype))

    def stem(self, x):
        """conv1 (7x7, stride 2), bn1, ReLU: the part before the max-pool."""
        return jax.nn.relu(self.bn1(self.stem_conv(x)))

    def pool(self, x):
        """torch MaxPool2d(3, 2, padding=1), which pads with -inf."""
        return max_pool_3x3_s2(x) if on_cpu() else _reduce_window_max_pool(x)
