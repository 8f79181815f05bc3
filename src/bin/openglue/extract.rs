//! `openglue extract`: Extract local features from an image.

use clap::Args;
use openglue::Error;

#[derive(Args)]
pub struct ExtractArgs {}

pub fn run(_a: ExtractArgs) -> Result<(), Error> {
    Err(Error::Config("`openglue extract` is not available yet".into()))
}
