//! Local features: keypoints with local affine frames (LAFs), responses and descriptors, the
//! features file format, and the LAF → side-information conversions of OpenGlue's positional
//! encoder.

pub mod file;
pub mod laf;

pub use file::Features;
pub use laf::SideInfoMethod;
