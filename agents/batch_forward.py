"""A batched forward pass whose result for each scene does not depend on the other scenes of the batch.

A trained policy acts one scene at a time (:meth:`agents.rl.SB3Policy.act`: a batch of one observation). Run
on a batch of B scenes, the same network gives slightly different numbers per scene (a few ulp): a linear
layer on B rows is one matrix product with B rows, whose kernel sums in another order than the product with
one row. Trajectories then drift apart and records change. :func:`rowwise_policy` returns the policy with its
matrix products replaced by products of one scene each, so that row i of a batched forward is, bit for bit,
the forward of scene i alone (``tests/test_rl_batch_forward.py`` checks it on the shipped weights):

* every ``nn.Linear`` becomes a :class:`RowwiseLinear`: a ``torch.baddbmm`` over the scenes, each batch
  element the product the layer computes for that scene alone (the same gemm call), or, for the shapes where
  ``baddbmm`` takes another kernel than ``nn.Linear`` (one output column; problems below
  :data:`SMALL_PRODUCT`), one ``F.linear`` call per scene;
* the extractors' attention products (their ``product`` attribute, :func:`agents.extractors.batched_product`)
  become one product per scene (:func:`rowwise_product`).

Every other operation of the forward (the goal-frame features, the masked softmax, the activations, SB3's
preprocessing and the Gaussian's mean) is elementwise or reduces within a scene, and gives the same bits in
a batch. The parameters are shared with the original policy (no copy), so later updates are seen.

Shapes: B = scenes, M = rows per scene (1, or the obstacles N), K = input size, P = output size.
"""

from __future__ import annotations

import copy
import math

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from torch import nn

from agents.extractors import EXTRACTORS, MaskedSelfAttention, RobotCrowdAttention

SMALL_PRODUCT = 400
"""``torch.bmm`` computes a batch element with M K P below this in a plain loop of its own (not the gemm that
``nn.Linear`` calls), so :class:`RowwiseLinear` calls ``F.linear`` per scene there."""


def rowwise_product(a: th.Tensor, b: th.Tensor) -> th.Tensor:
    """``a @ b`` (B, ..., M, K) @ (B, ..., K, P) -> (B, ..., M, P), each scene's result that of the scene alone.

    Each scene's product is the call a batch of that scene alone makes (``a[i:i+1] @ b[i:i+1]``: a ``torch.bmm``
    over the scene's ``...`` matrices, each in its own layout, row-major or transposed). ``torch.bmm`` takes
    another kernel for a batch of one matrix than for larger batches, but not by the batch's size otherwise, and
    below :data:`SMALL_PRODUCT` computes each matrix in a plain loop of its own: so where a scene holds several
    matrices (the heads of an attention) or the product is small, one ``bmm`` over every scene's matrices, laid
    out as the scene's own (:func:`_items`), gives each scene its own bits; elsewhere the product runs scene by
    scene.
    """
    m, k = a.shape[-2:]
    p = b.shape[-1]
    if math.prod(a.shape[1:-2]) > 1 or m * k * p < SMALL_PRODUCT:
        a3, b3 = _items(a), _items(b)
        if a3 is not None and b3 is not None:
            return th.bmm(a3, b3).reshape(*a.shape[:-2], m, p)
    return th.cat([x @ y for x, y in zip(a.split(1), b.split(1), strict=True)])  # the views a[i:i+1], b[i:i+1]


def _items(x: th.Tensor) -> th.Tensor | None:
    """``x`` (B, ..., R, C) as one batch of matrices (-1, R, C), each row-major or transposed as in ``x``.

    None where a matrix of ``x`` is neither (the scene's own call would lay it out otherwise).
    """
    rows, cols = x.shape[-2:]
    if x.stride(-1) == 1 or cols == 1:
        return x.reshape(-1, rows, cols)
    if x.stride(-2) == 1 or rows == 1:
        return x.transpose(-1, -2).reshape(-1, cols, rows).transpose(-1, -2)
    return None


class RowwiseLinear(nn.Module):
    """``layer`` applied to a batch of scenes, each scene's output that of ``layer`` on that scene alone.

    Input (B, K) (one row per scene) or (B, M, K) (M rows per scene) -> (B, P) or (B, M, P); the weight and
    bias are ``layer``'s (shared, not copied).

    :param layer: the linear layer (with a bias).
    """

    def __init__(self, layer: nn.Linear) -> None:
        super().__init__()
        if layer.bias is None:
            raise ValueError("RowwiseLinear needs a layer with a bias (every layer of the extractors and SB3 heads)")
        self.layer = layer

    def forward(self, x: th.Tensor) -> th.Tensor:
        """(B, K) or (B, M, K) -> (B, P) or (B, M, P), row i equal to ``layer(x[i:i+1])``."""
        weight, bias = self.layer.weight, self.layer.bias
        p, k = weight.shape
        rows = x.shape[1] if x.dim() == 3 else 1
        if p == 1 or rows * k * p < SMALL_PRODUCT:
            return th.cat([F.linear(row, weight, bias) for row in x.split(1)])  # row i: the view x[i:i+1]
        b = x.shape[0]
        x3 = x.contiguous() if x.dim() == 3 else x.unsqueeze(1)
        out = th.baddbmm(bias.expand(b, rows, p), x3, weight.t().expand(b, k, p))
        return out if x.dim() == 3 else out.squeeze(1)


def rowwise_policy(policy: BasePolicy) -> BasePolicy:
    """A copy of ``policy`` whose forward on a batch gives each scene the result of a batch of that scene alone.

    The copy shares ``policy``'s parameters (see the module docstring for what is replaced). It is meant for
    inference (``torch.no_grad``, ``set_training_mode(False)``).

    Args:
        policy: an SB3 policy (``model.policy``) with an extractor of :data:`agents.extractors.EXTRACTORS` and
            heads made of ``nn.Linear`` layers and activations (SB3's ``MlpExtractor``).

    Raises:
        ValueError: another extractor, or a layer of a kind the copy cannot make row-independent.
    """
    for extractor in {id(e): e for e in _extractors(policy)}.values():
        if type(extractor) not in EXTRACTORS.values():
            known = sorted(EXTRACTORS)
            raise ValueError(f"rowwise_policy knows the extractors {known}, not {type(extractor).__name__}")
    for module in policy.modules():
        if next(module.children(), None) is None and not isinstance(module, _ROW_INDEPENDENT):
            raise ValueError(f"rowwise_policy cannot make {type(module).__name__} independent of its batch")
    shared = {id(t): t for t in (*policy.parameters(), *policy.buffers())}
    rowwise = copy.deepcopy(policy, memo=shared)
    for module in list(rowwise.modules()):
        if isinstance(module, (MaskedSelfAttention, RobotCrowdAttention)):
            module.product = rowwise_product
        for name, child in list(module.named_children()):
            if type(child) is nn.Linear:
                setattr(module, name, RowwiseLinear(child))
    return rowwise


_ROW_INDEPENDENT = (nn.Linear, nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.Identity)
"""Layers whose batched output is, row by row, their output on one row (``nn.Linear`` once replaced)."""


def _extractors(policy: BasePolicy) -> list[nn.Module]:
    """The features extractors of an SB3 policy (shared or one per head)."""
    names = ("features_extractor", "pi_features_extractor", "vf_features_extractor")
    return [getattr(policy, n) for n in names if getattr(policy, n, None) is not None]
