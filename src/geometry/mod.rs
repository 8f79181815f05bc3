//! Two-view geometry: minimal solvers, MAGSAC++, pose recovery and the paper's metrics.
