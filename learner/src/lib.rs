//! Ensemble Q-learner, training-count estimator and the UBRL decision rule (filled by the learner issue).
