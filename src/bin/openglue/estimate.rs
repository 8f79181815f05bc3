//! `openglue estimate`: Estimate two-view geometry from correspondences.

use clap::Args;
use openglue::Error;

#[derive(Args)]
pub struct EstimateArgs {}

pub fn run(_a: EstimateArgs) -> Result<(), Error> {
    Err(Error::Config("`openglue estimate` is not available yet".into()))
}
