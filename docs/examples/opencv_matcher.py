"""An OpenCV matcher benchmarked from outside forestbench: Shi-Tomasi corners, ORB descriptors, mutual NN."""

import cv2
import numpy as np

from forestbench.baselines import Baseline
from forestbench.core.types import Features, Matches


class CornerOrb(Baseline):
    summary = "OpenCV Shi-Tomasi corners + ORB descriptors + mutual Hamming nearest neighbour"
    licence = "Apache-2.0 (OpenCV)"
    default_conf = {"quality": 0.001}  # corner quality relative to the best corner; lower finds more

    def _setup(self):
        self.gftt = cv2.GFTTDetector_create(int(self.conf["max_keypoints"]), float(self.conf["quality"]))
        self.orb = cv2.ORB_create()  # describes the corners (it drops those too close to the border)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)  # crossCheck: mutual matches only

    def extract(self, view):
        gray = cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY)
        kps, desc = self.orb.compute(gray, self.gftt.detect(gray))
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc  # None: no corners
        return Features([k.pt for k in kps], [k.response for k in kps], desc, gray.shape[::-1])

    def match(self, f0, f1):
        ms = self.bf.match(f0.descriptors, f1.descriptors) if len(f0) and len(f1) else []
        idx0, idx1 = [m.queryIdx for m in ms], [m.trainIdx for m in ms]
        return Matches.from_indices(f0, f1, idx0, idx1, [1.0 - m.distance / 256 for m in ms])
