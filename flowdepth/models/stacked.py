"""Inference form of the PWC-Net dense estimator: the same weights, regrouped by input block.

A dense block reads ``cat([y_{k-1}, ..., y_0, x0])`` at layer k; a convolution is linear in its
input channels, so layer k's pre-activation is the sum of one convolution per block. Grouping
those per-block convolutions by the block they READ turns the 5 dense convs, the flow predictor
(2 output channels), the feature deconvolution (2 output channels) and, at the finest level, the
first context conv into 6 wider convolutions (one per block: x0, y_0 .. y_4), each computed once
and split. Why it pays on CPU: convolutions with 2 output channels run at a few GFLOP/s in
oneDNN (an 80x256 one costs as much as a 64-channel conv), the growing concatenations are never
materialised, and wide convolutions run closest to peak. Multiply-adds are unchanged; only the
summation order differs (float32 round-off; under bfloat16 autocast each piece is rounded to
bfloat16 once, the flow predictor's pieces are summed in float32 and the others in bfloat16).

The ``ConvTranspose2d(k=4, s=2, p=1)`` feature upsampling is rewritten as a 3x3 convolution with
4 sub-pixel phases per output channel followed by ``pixel_shuffle(2)`` (:func:`deconv_as_conv`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .flow_decoder import DENSE_CHANNELS, ContextNetwork, DenseFlowEstimator
from .layers import LEAKY_SLOPE, autocast_enabled_for, crop_to, float32_flow

# ConvTranspose2d(k=4, s=2, p=1): output row 2m + a reads input row m + d with kernel row
# ``a + 1 - 2d``; the two (d, kernel row) taps of each phase a.
_PHASE_TAPS = {0: ((0, 1), (-1, 3)), 1: ((0, 2), (1, 0))}


def deconv_as_conv(deconv: nn.ConvTranspose2d) -> torch.Tensor:
    """Weight ``(4 * C_out, C_in, 3, 3)`` of a padding-1 3x3 conv equal to ``deconv`` before
    ``pixel_shuffle(2)`` (channel ``c * 4 + 2a + b`` is output channel c at sub-pixel (a, b)).

    ``deconv`` must be ``ConvTranspose2d(C_in, C_out, 4, stride=2, padding=1)``; its bias is not
    included (add it after the shuffle).
    """
    if (
        deconv.kernel_size != (4, 4)
        or deconv.stride != (2, 2)
        or deconv.padding != (1, 1)
        or deconv.dilation != (1, 1)
        or deconv.groups != 1
        or deconv.output_padding != (0, 0)
    ):
        raise ValueError(
            f"deconv_as_conv needs a 4x4 stride-2 padding-1 deconvolution, got {deconv}"
        )
    weight = deconv.weight  # (C_in, C_out, 4, 4)
    c_in, c_out = weight.shape[:2]
    conv = weight.new_zeros(c_out, 2, 2, c_in, 3, 3)
    for a, row_taps in _PHASE_TAPS.items():
        for b, col_taps in _PHASE_TAPS.items():
            for dy, ky in row_taps:
                for dx, kx in col_taps:
                    conv[:, a, b, :, dy + 1, dx + 1] = weight[:, :, ky, kx].t()
    return conv.reshape(4 * c_out, c_in, 3, 3)


def _block(weight: torch.Tensor, layers_before: int, source: int, x0_channels: int) -> torch.Tensor:
    """Input-channel slice of ``weight`` that reads ``source`` (-1 = x0, j = y_j) for a consumer
    whose input is ``cat([y_{n-1}, ..., y_0, x0])`` with ``n = layers_before``."""
    widths = DENSE_CHANNELS[:layers_before]
    if source < 0:
        start, width = sum(widths), x0_channels
    else:
        start, width = sum(widths[source + 1 :]), widths[source]
    return weight[:, start : start + width]


@dataclass(frozen=True)
class StackedWeights:
    """Per source block (x0, y_0 .. y_4): one conv weight for every consumer of the block, its
    split sizes, and (x0 block only) the consumers' biases. ``final_consumers`` counts the
    consumers that read every block: the flow predictor, then the first context conv and the
    feature deconvolution where present."""

    weights: list[torch.Tensor]
    biases: list[torch.Tensor | None]
    sizes: list[list[int]]
    final_consumers: int

    def to(self, dtype: torch.dtype) -> StackedWeights:
        return StackedWeights(
            [w.to(dtype) for w in self.weights],
            [None if b is None else b.to(dtype) for b in self.biases],
            self.sizes,
            self.final_consumers,
        )


def stacked_weights(
    estimator: DenseFlowEstimator, context: ContextNetwork | None, upsample: bool
) -> StackedWeights:
    """The regrouped weights :func:`stacked_dense_forward` convolves with (differentiable)."""
    c0 = estimator.in_channels
    layers = len(estimator.dense)
    final_consumers = [(estimator.predict_flow.weight, estimator.predict_flow.bias)]
    if context is not None:
        first_context = context.layers[0][0]
        final_consumers.append((first_context.weight, first_context.bias))
    if upsample:
        final_consumers.append(
            (deconv_as_conv(estimator.upfeat), estimator.upfeat.bias.repeat_interleave(4))
        )
    dense = [(seq[0].weight, seq[0].bias) for seq in estimator.dense]
    weights, biases, sizes = [], [], []
    for source in range(-1, layers):
        parts = [_block(dense[k][0], k, source, c0) for k in range(source + 1, layers)]
        parts += [_block(w, layers, source, c0) for w, _ in final_consumers]
        weights.append(torch.cat(parts))
        sizes.append([p.shape[0] for p in parts])
        # every consumer reads x0, so the x0 block's convolution adds all the biases
        biases.append(torch.cat([b for _, b in dense + final_consumers]) if source < 0 else None)
    return StackedWeights(weights, biases, sizes, len(final_consumers))


def _cached_stacked_weights(
    estimator: DenseFlowEstimator, context: ContextNetwork | None, upsample: bool, x0: torch.Tensor
) -> StackedWeights:
    """``stacked_weights`` built once per weight version and compute dtype, for calls without
    gradients.

    The cache is one entry on ``estimator`` (each estimator runs with one context / upsample
    setting), rebuilt when that setting, a parameter's storage or in-place version, the compute
    dtype or the device changes. Changes made
    through ``parameter.data`` do not move the version counter: after those, delete
    ``estimator._stacked_cache``. Under autocast the entry holds the weights already cast to the
    autocast dtype; autocast would cast these non-leaf tensors again on every call.
    """
    parameters = [p for m in (estimator, context) if m is not None for p in m.parameters()]
    if torch.compiler.is_compiling() or any(p.is_inference() for p in parameters):
        # a traced graph cannot compare data pointers, and inference tensors (parameters
        # created under inference_mode) have no version counter to invalidate on
        return stacked_weights(estimator, context, upsample)
    dtype = torch.get_autocast_dtype(x0.device.type) if autocast_enabled_for(x0) else x0.dtype
    versions = tuple((p.data_ptr(), p._version) for p in parameters)
    token = (id(context), upsample, dtype, x0.device, versions)
    entry = estimator.__dict__.get("_stacked_cache")
    if entry is None or entry[0] != token:
        with torch.inference_mode(False), torch.no_grad():
            entry = (token, stacked_weights(estimator, context, upsample).to(dtype))
        estimator.__dict__["_stacked_cache"] = entry
    return entry[1]


def _accumulate(total: torch.Tensor, piece: torch.Tensor) -> torch.Tensor:
    """``total + piece``, in place into ``total`` (a split of a convolution's output, or a float32
    sum) where autograd does not track it: autograd forbids in-place writes to split views."""
    if total.requires_grad or piece.requires_grad:
        return total + piece
    return total.add_(piece)


def stacked_dense_forward(
    estimator: DenseFlowEstimator,
    x0: torch.Tensor,
    up_flow: torch.Tensor | None,
    context: ContextNetwork | None = None,
    upsample_size: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """``estimator(x0, up_flow)`` (+ context residual, + ``estimator.upsample``) without the dense
    concatenations.

    Args:
        x0: (N, estimator.in_channels, h, w) estimator input.
        up_flow: (N, 2, h, w) coarser flow in pixels of this level, or ``None``.
        context: add ``context(features)`` to the flow (the finest level).
        upsample_size: also return ``estimator.upsample(flow, features, upsample_size)``.

    Returns:
        flow (N, 2, h, w), and up_flow, up_feat (N, 2, *upsample_size) or ``None, None``.

    With gradients disabled the regrouped weights are cached on ``estimator`` (see
    ``_cached_stacked_weights``); with gradients on they are rebuilt each call and stay
    differentiable.
    """
    upsample = upsample_size is not None
    if torch.is_grad_enabled():
        stacked = stacked_weights(estimator, context, upsample)
    else:
        stacked = _cached_stacked_weights(estimator, context, upsample, x0)
    layers = len(estimator.dense)
    finals: list[torch.Tensor | None] = [None] * stacked.final_consumers
    pending: list[torch.Tensor | None] = [None] * layers
    source = x0
    # Under autocast the flow predictor's partial sums are added in float32: bfloat16 sums made
    # its output, a small difference of six large pieces, 6x less accurate than the plain
    # path's single convolution. Every other sum feeds a convolution, which rounds it to
    # bfloat16 anyway, so it is added in place in the convolution's output dtype (float32 sums
    # there cost ~28 ms of a 320x1024 pair in casts and gave the flow no accuracy). A model cast
    # to bfloat16 (no autocast) keeps its dtype throughout.
    flow_sum_dtype = torch.float32 if autocast_enabled_for(x0) else x0.dtype
    for block, source_index in enumerate(range(-1, layers)):
        out = F.conv2d(source, stacked.weights[block], stacked.biases[block], padding=1)
        pieces = torch.split(out, stacked.sizes[block], dim=1)
        for offset, k in enumerate(range(source_index + 1, layers)):
            piece = pieces[offset]
            pending[k] = piece if pending[k] is None else _accumulate(pending[k], piece)
        for i, piece in enumerate(pieces[layers - source_index - 1 :]):
            if finals[i] is None:
                finals[i] = piece.to(flow_sum_dtype) if i == 0 else piece
            else:
                finals[i] = _accumulate(finals[i], piece)
        if source_index + 1 < layers:
            k = source_index + 1
            source = F.leaky_relu(pending[k], LEAKY_SLOPE)
            pending[k] = None

    flow = float32_flow(finals[0])
    if up_flow is not None:
        flow = flow + up_flow
    if context is not None:
        hidden = F.leaky_relu(finals[1], LEAKY_SLOPE)
        flow = flow + context.predict_flow(context.layers[1:](hidden))
    if not upsample:
        return flow, None, None
    up_feat = F.pixel_shuffle(finals[-1], 2)
    return flow, estimator.upsample_flow(flow, upsample_size), crop_to(up_feat, upsample_size)
