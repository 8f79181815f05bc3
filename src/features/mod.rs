//! Local features: keypoints with local affine frames (LAFs), responses and descriptors, the
//! features file format, the LAF → side-information conversions of OpenGlue's positional
//! encoder, non-maximum suppression and SIFT extraction.

pub mod affnet_hardnet;
pub mod file;
pub mod laf;
pub mod nms;
pub mod sift;
pub mod superpoint;

pub use file::Features;
pub use laf::SideInfoMethod;
