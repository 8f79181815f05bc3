//! The OpenGlue matcher: layers, attention, the GNN, optimal transport, match extraction and
//! weight loading. See [`matcher`] for the forward pass.

pub mod attention;
pub mod config;
pub mod gnn;
pub(crate) mod kernels;
pub mod layers;
pub mod matcher;
pub mod matches;
pub mod sinkhorn;
pub mod weights;

pub use attention::AttentionKind;
pub use config::{ConfigHints, MatcherConfig};
pub use matcher::{MatchOutput, OpenGlue};
pub use matches::Matches;
