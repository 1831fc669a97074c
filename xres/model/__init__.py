"""The XRCNet model, in forward order.

resize -> backbone (ResNet + FPN: fine 1/4 and coarse 1/16 features) -> correlation (4D, coarse)
-> mutual matching, neighbourhood consensus, mutual matching -> reweight (DualRC: coarse map
re-weights the fine correlation of each query) -> extract (queries, mutual check, top-N).

``matcher.match_pair`` runs them for one pair as numbered stages: ``features`` (stage 1),
then a search of ``searches`` (the dense reference or the fast path of ``fast``) for the
coarse, query and mutual stages.
"""
