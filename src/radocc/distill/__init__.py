"""Distillation losses: RDC, SAD, RSC, the paper's baselines, and the one-call RenderedDistillation."""
from radocc.distill.baselines import (
    BEVDistillLoss,
    FeatureKDLoss,
    ProbKDLoss,
    SILogLoss,
    feature_kd_loss,
    prob_kd_loss,
    silog_loss,
)
from radocc.distill.rdc import KL_REDUCTIONS, RDC_VARIANTS, RDCLoss, rdc_loss
from radocc.distill.rendered import DistillRenders, RenderedDistillation, ray_class_weights
from radocc.distill.rsc import (
    RSCLoss,
    SADLoss,
    SemanticKLLoss,
    rsc_loss,
    sad_loss,
    segment_affinity,
    segment_embeddings,
    semantic_kl_loss,
)

__all__ = [
    "rdc_loss", "RDCLoss", "RDC_VARIANTS", "KL_REDUCTIONS", "sad_loss", "SADLoss", "semantic_kl_loss", "SemanticKLLoss",
    "rsc_loss", "RSCLoss", "segment_embeddings", "segment_affinity", "prob_kd_loss", "ProbKDLoss",
    "feature_kd_loss", "FeatureKDLoss", "BEVDistillLoss", "silog_loss", "SILogLoss",
    "RenderedDistillation", "DistillRenders", "ray_class_weights",
]
