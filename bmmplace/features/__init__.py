"""Features and their bits: SIFT, whole-image HOG and Algorithm 1 (vision, featuredb); laser blocks."""
