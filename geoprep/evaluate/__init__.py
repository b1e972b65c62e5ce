"""The evaluation protocol of the field (Eigen et al., Garg et al., Godard et al.) and the
paper's Table 1 metrics, in numpy float64; per image and per semantic category."""
