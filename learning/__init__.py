"""Parameter learning for the failure-isolation HHMMs: counting, EM, gradient fitting, saving."""

from learning.counting import SupervisedFit, estimate_noisy_or, fit_supervised, label_counts
from learning.em import EMResult, expected_counts, fit_em
from learning.stats import full_structure, normalise, pseudo_counts, structure_mask

__all__ = ["structure_mask", "full_structure", "pseudo_counts", "normalise", "fit_supervised",
           "label_counts", "estimate_noisy_or", "SupervisedFit", "fit_em", "expected_counts", "EMResult"]
