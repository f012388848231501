"""The Bernoulli mixture (base loop, MAP-EM, VB), eq. 4, and the calibration above both."""
