"""A torch model with a weights file, benchmarked from outside forestbench: Harris corners and
normalised patches, matched by mutual nearest neighbour of their correlation.

The network's filters (image gradients, the structure-tensor window) are its weights: they are read
from ``harris_patches.pth``, found like every weight file (``--weights-dir``, ``$FORESTBENCH_WEIGHTS``,
the user cache), loaded with ``weights_only=True`` and strictly. ``write_weights`` writes that file
(a trained model's file would come from its publisher instead, with its sha256 in the WeightSpec).
"""

import torch
import torch.nn.functional as F
from torch import nn

from forestbench.baselines import Baseline, WeightSpec
from forestbench.baselines.base import image_to_tensor
from forestbench.baselines.weights import load_state_dict_strict, safe_torch_load
from forestbench.core.types import Features, Matches

WEIGHTS = WeightSpec(
    filename="harris_patches.pth",
    sha256=None,  # a published file gives its sha256 here, and a copy with another digest is refused
    licence="GPL-3.0-or-later",
    url="docs/examples/torch_matcher.py (write_weights)",
)


class HarrisPatchNet(nn.Module):
    """(1, 1, H, W) gray in [0, 1] -> Harris response (H, W) and 9x9 patches (81, H * W)."""

    def __init__(self):
        super().__init__()
        self.gradient = nn.Conv2d(1, 2, 3, padding=1, bias=False)  # d/dx, d/dy
        self.window = nn.Conv2d(3, 3, 5, padding=2, groups=3, bias=False)  # sums Ix^2, Iy^2, IxIy

    def forward(self, image):
        g = self.gradient(image)
        s = self.window(torch.cat([g[:, :1] ** 2, g[:, 1:] ** 2, g[:, :1] * g[:, 1:]], 1))[0]
        response = s[0] * s[1] - s[2] ** 2 - 0.04 * (s[0] + s[1]) ** 2
        return response, F.unfold(F.pad(image, (4, 4, 4, 4), mode="replicate"), 9)[0]


def write_weights(path):
    """The filters as a state dict: Sobel gradients and a 5x5 Gaussian window (sigma 1)."""
    sobel = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8
    gauss = torch.exp(-((torch.arange(5.0) - 2) ** 2) / 2)
    window = torch.outer(gauss, gauss) / torch.outer(gauss, gauss).sum()
    state = {
        "gradient.weight": torch.stack([sobel, sobel.T])[:, None],
        "window.weight": window.expand(3, 1, 5, 5),
    }
    torch.save({k: v.contiguous() for k, v in state.items()}, path)


class HarrisPatches(Baseline):
    summary = "Harris corners + normalised 9x9 patches, mutual NN (a torch model with a weights file)"
    licence = "GPL-3.0-or-later"
    weights = (WEIGHTS,)
    default_conf = {
        "nms_radius": 3,  # a corner is the largest response within this many pixels
        "border": 8,  # no corners this close (px) to the image border
    }

    def _setup(self):
        path = self.weight_path(WEIGHTS)
        self.net = HarrisPatchNet()
        load_state_dict_strict(self.net, safe_torch_load(path), path)
        self.net.eval().to(self.device)

    @torch.inference_mode()
    def extract(self, view):
        image = image_to_tensor(view.image, self.device, gray=True)
        response, patches = self.net(image)
        r, b = int(self.conf["nms_radius"]), int(self.conf["border"])
        peak = response == F.max_pool2d(response[None], 2 * r + 1, 1, r)[0]
        peak[:b], peak[-b:], peak[:, :b], peak[:, -b:] = False, False, False, False
        score = torch.where(peak & (response > 0), response, torch.zeros_like(response)).flatten()
        top = score.topk(min(int(self.conf["max_keypoints"]), int((score > 0).sum()))).indices
        desc = patches[:, top].T
        desc = F.normalize(desc - desc.mean(1, keepdim=True), dim=1)
        w = response.shape[1]
        kpts = torch.stack([top % w, top // w], 1).float()  # pixel centres, strongest first
        return Features(
            kpts.cpu().numpy(), score[top].cpu().numpy(), desc.cpu().numpy(), (w, response.shape[0])
        )

    @torch.inference_mode()
    def match(self, f0, f1):
        if not len(f0) or not len(f1):
            return Matches.from_indices(f0, f1, [], [], [])
        sim = (
            torch.from_numpy(f0.descriptors).to(self.device)
            @ torch.from_numpy(f1.descriptors).to(self.device).T
        )
        nn01, nn10 = sim.argmax(1), sim.argmax(0)
        idx0 = torch.nonzero(nn10[nn01] == torch.arange(len(nn01), device=sim.device))[:, 0]
        return Matches.from_indices(f0, f1, idx0.cpu(), nn01[idx0].cpu(), sim[idx0, nn01[idx0]].cpu())
