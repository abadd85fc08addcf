"""Maximum spanning tree initialisation (the paper's greedy solution).

Edge weights are the probabilities of each ordered pair's best relative rotation. For every
unordered pair the more confident direction supplies the edge; scipy finds the spanning tree of
largest total confidence and the rotations are propagated outward from camera 0 (R_0 = I).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.base import (
    SolverResult,
    best_relative,
    camera_confidence,
    joint_score,
)


def spanning_tree(prob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum spanning tree of confidences prob (N, N) -> (BFS order from 0, predecessors)."""
    w = np.maximum(prob, prob.T)
    # Maximising Σw is minimising Σ(2 - w); the costs stay > 0 so scipy keeps every edge.
    cost = np.triu(2.0 - w, k=1)
    tree = minimum_spanning_tree(csr_matrix(cost))
    order, pred = breadth_first_order(tree, 0, directed=False, return_predecessors=True)
    return order, pred


@torch.no_grad()
def mst(scorer: Scorer) -> SolverResult:
    """Rotations (N, 3, 3) from the maximum spanning tree of pairwise confidences, R_0 = I."""
    n = scorer.n
    best, prob = best_relative(scorer)
    R = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
    p = prob.numpy()
    order, pred = spanning_tree(p)
    for child in order[1:]:
        parent = int(pred[child])
        # R_child_from_parent from whichever direction of the pair is more confident.
        if p[parent, child] >= p[child, parent]:
            rel = best[parent, child]
        else:
            rel = best[child, parent].T
        R[child] = rel @ R[parent]
    edges = [(int(pred[c]), int(c)) for c in order[1:]]
    score = float(joint_score(scorer, R))
    info = {"method": "mst", "edges": edges}
    return SolverResult(R, [score], camera_confidence(scorer, R), info)
