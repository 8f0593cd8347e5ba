"""roofline: the MAC counter on modules counted by hand, and the matmul peak measurement."""

import pytest
import torch
from torch import nn

from ccnext_core.evaluation import roofline


class _Tiny(nn.Module):
    """conv 3->4 3x3 pad 1, depthwise 4 3x3 pad 1, then a 4->5 linear on each pixel, then q @ k^T."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, padding=1)
        self.dw = nn.Conv2d(4, 4, 3, padding=1, groups=4)
        self.fc = nn.Linear(4, 5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.dw(self.conv(x)))  # relu: elementwise, not counted
        rows = self.fc(y.flatten(2).transpose(1, 2))  # (1, H*W, 5)
        return rows @ rows.transpose(1, 2)  # (1, H*W, H*W)


def test_count_macs_of_a_tiny_module_by_hand():
    h, w = 6, 8
    pixels = h * w
    by_hand = (pixels * 4 * 3 * 9  # conv: every output pixel and channel, 3 inputs x 9 taps
               + pixels * 4 * 9  # depthwise: one input channel per output channel
               + pixels * 4 * 5  # linear
               + pixels * pixels * 5)  # (HW x 5) @ (5 x HW)
    assert roofline.count_macs(_Tiny(), torch.rand(1, 3, h, w)) == by_hand


def test_count_macs_scales_with_the_input():
    conv = nn.Conv2d(2, 3, 1)
    assert roofline.count_macs(conv, torch.rand(1, 2, 4, 4)) == 16 * 6
    assert roofline.count_macs(conv, torch.rand(2, 2, 8, 4)) == 2 * 32 * 6


@pytest.mark.parametrize("precision", ["fp32", "bf16", "int8"])
def test_matmul_peak_is_positive_or_names_why_not(precision):
    peak = roofline.matmul_peak(precision, size=128, repeats=2)
    assert peak.precision == precision and peak.size == 128
    if precision == "fp32":
        assert peak.gmacs is not None
    if peak.gmacs is None:
        assert peak.reason and "unsupported on this CPU" in peak.describe()
    else:
        assert peak.gmacs > 0 and "GMAC/s" in peak.describe()


def test_matmul_peak_rejects_unknown_precision():
    with pytest.raises(ValueError, match="precision"):
        roofline.matmul_peak("fp8")


def test_share_of_peak():
    peak = roofline.Peak("fp32", 50.0, 2048)
    assert roofline.share_of_peak(10_000_000_000, 0.25, peak) == pytest.approx(0.8)  # 40 of 50 GMAC/s
    assert roofline.share_of_peak(1, 1.0, roofline.Peak("bf16", None, 2048, "no kernel")) is None


def test_the_fp32_peak_is_the_faster_of_torch_mm_and_onednn():
    """torch.mm goes to MKL, which runs its AVX2 code on AMD CPUs (79 vs oneDNN's 181 GMAC/s measured on
    an AMD EPYC, issue 24): the peak takes the faster engine and names the other."""
    peak = roofline.matmul_peak("fp32", size=256, repeats=2)
    assert peak.engine in roofline.ENGINES and peak.gmacs > 0
    if torch.backends.mkldnn.is_available():
        other = next(e for e in roofline.ENGINES if e != peak.engine)
        assert other in peak.others and other in peak.describe()
    with torch.inference_mode():
        for engine in roofline.ENGINES if torch.backends.mkldnn.is_available() else ("torch.mm",):
            assert roofline.product_call("fp32", 16, engine)().shape == (16, 16)
    with pytest.raises(ValueError, match="engine"):
        roofline.product_call("fp32", 16, "cuBLAS")


def test_a_slow_rate_never_prints_as_zero():
    assert "0.31 GMAC/s" in roofline.Peak("bf16", 0.31, 2048).describe()
    assert "181 GMAC/s" in roofline.Peak("fp32", 181.2, 2048, engine="oneDNN").describe()
