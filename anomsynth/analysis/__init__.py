"""Analysis: where did the edit change the image?

features (registry of dense extractors) -> upsample (bilinear / joint bilateral) -> score
(1 - cosine; Euclidean for CIELAB / texture) -> fused spaces calibrated against their null (the
content null: the change expected of in-distribution content like each pixel's) -> segments
(SAM / superpixels at several scales, disjoint, segment mean) -> anomaly map; embed gives a
t-SNE/PCA colour picture of the features. :class:`Analyzer` runs the whole chain; its settings
are :class:`anomsynth.AnalyzerConfig` (defined in :mod:`~anomsynth.analysis.analyzer_config`).
"""

from anomsynth.analysis.analyze import AnalysisResult, Analyzer
from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.analysis.registry import available_features, load_features, register_features
from anomsynth.analysis.score import cosine_distance_map, rgb_difference, ssim_map
from anomsynth.analysis.segments import disjoint_masks, segment_mean
from anomsynth.analysis.upsample import JBUStack, upsample

__all__ = [
    "Analyzer", "AnalysisResult", "FeatureExtractor", "available_features",
    "load_features", "register_features", "cosine_distance_map", "rgb_difference", "ssim_map",
    "disjoint_masks", "segment_mean", "JBUStack", "upsample",
]
