"""Features and matching: seed matchers, keypoint graph, feature cache (moved from endomix.labels.sfm)."""
