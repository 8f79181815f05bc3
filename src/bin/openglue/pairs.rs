//! `openglue pairs`: a pairs file for `match-pairs` from a folder of images or a list of them.
//!
//! ```text
//! openglue pairs exhaustive DIR|LIST [--output PAIRS.txt]
//! openglue pairs sequential [--window 10] [--loop] DIR|LIST [--output PAIRS.txt]
//! ```
//!
//! The pairings are `openglue::pipeline::pair_generation`'s. A directory is searched recursively
//! for files whose extension the decoder reads (see [`IMAGE_EXTENSIONS`]); the paths are written
//! relative to it with `/` separators and sorted by their bytes, so every OS writes the same file.
//! Symbolic links to files are listed, links to directories are not followed (no cycles). Any
//! other path is read as a list: one image path per line, in its order, blank lines and `#`
//! comments skipped, a leading byte-order mark dropped. The pairs go to stdout, or to `--output`
//! through the usual checked, staged write.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use openglue::core::text::{clip, strip_bom};
use openglue::pipeline::pair_generation::{check_image_name, pairs_text, Pairing};
use openglue::Error;

use crate::common::{read, Outputs, TEXT};

/// Extensions (compared without case) of the files a directory search lists: the formats the
/// `images` feature decodes.
pub const IMAGE_EXTENSIONS: [&str; 8] = ["png", "jpg", "jpeg", "pnm", "pgm", "ppm", "tif", "tiff"];

#[derive(Args)]
pub struct PairsArgs {
    #[command(subcommand)]
    mode: Mode,
}

#[derive(Subcommand)]
enum Mode {
    /// Every unordered pair of images once (hloc's pairs_from_exhaustive).
    Exhaustive(Source),
    /// Each image with the next --window images (hloc's pairs_from_sequential without its
    /// quadratic overlap or retrieval loop closure).
    Sequential(SequentialArgs),
}

#[derive(Args)]
struct Source {
    /// A directory of images (searched recursively), or a text file with one image path per line.
    input: PathBuf,
    /// Write the pairs to this file instead of stdout.
    #[arg(long, short)]
    output: Option<PathBuf>,
}

#[derive(Args)]
struct SequentialArgs {
    #[command(flatten)]
    source: Source,
    /// How many following images each image is paired with (hloc's overlap), at least 1.
    #[arg(long, default_value_t = 10)]
    window: usize,
    /// Treat the sequence as a ring: the last images are also paired with the first ones.
    #[arg(long = "loop")]
    wrap: bool,
}

pub fn run(a: PairsArgs) -> Result<(), Error> {
    let (source, pairing) = match a.mode {
        Mode::Exhaustive(source) => (source, Pairing::Exhaustive),
        Mode::Sequential(s) => {
            if s.window == 0 {
                return Err(Error::invalid(
                    "--window",
                    "it is 0, which pairs nothing; expected at least 1 following image",
                ));
            }
            (s.source, Pairing::sequential(s.window, s.wrap)?)
        }
    };
    let outputs = match &source.output {
        Some(path) => Some(Outputs::new(&[&source.input], &[("--output", path)])?),
        None => None,
    };
    let names = image_names(&source.input)?;
    let n = names.len();
    let count = pairing.count(n);
    let bytes: u128 =
        (0..n).map(|i| pairing.partners(n, i) as u128 * names[i].len() as u128).sum::<u128>() + 2 * count as u128;
    if bytes > TEXT.max_bytes as u128 {
        return Err(Error::invalid(
            "pairs",
            format!(
                "{count} pairs of {n} images would make a pairs file of {bytes} bytes, over the limit of {} bytes \
                 that match-pairs reads; use a smaller --window or fewer images",
                TEXT.max_bytes
            ),
        ));
    }
    let text = pairs_text(&names, pairing)?;
    if count == 0 {
        eprintln!("note: only 1 image in {}, so there are no pairs", source.input.display());
    } else {
        eprintln!("{count} pairs of {n} images");
    }
    match (outputs, &source.output) {
        (Some(mut outputs), Some(path)) => {
            outputs.stage(path, text.as_bytes())?;
            outputs.commit()
        }
        _ => {
            let mut out = std::io::stdout().lock();
            out.write_all(text.as_bytes())
                .and_then(|_| out.flush())
                .map_err(|e| Error::io_with_source("<stdout>", format!("cannot write the pairs: {e}"), e))
        }
    }
}

/// The images of `input`: a directory's, sorted, or a list's, in order; at least one.
fn image_names(input: &Path) -> Result<Vec<String>, Error> {
    let err = |message: String| Error::Io { path: input.display().to_string(), message };
    let meta = std::fs::metadata(input).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => {
            err("does not exist; expected a directory of images or a text file listing them".into())
        }
        _ => err(format!("cannot read: {e}")),
    })?;
    let names = if meta.is_dir() { directory_images(input)? } else { list_images(input)? };
    if names.is_empty() {
        return Err(err(if meta.is_dir() {
            format!("no images were found (files ending in .{}, in any case)", IMAGE_EXTENSIONS.join(", ."))
        } else {
            "no images were found: the list has no lines other than blank lines and # comments".into()
        }));
    }
    Ok(names)
}

fn is_image(name: &str) -> bool {
    Path::new(name)
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// The image paths under `root`, relative to it with `/` separators, in byte order.
fn directory_images(root: &Path) -> Result<Vec<String>, Error> {
    let mut names = Vec::new();
    // Directories still to list: their path and their path relative to `root` ("" for root).
    let mut pending = vec![(root.to_path_buf(), String::new())];
    while let Some((dir, rel)) = pending.pop() {
        let dir_err =
            |e: std::io::Error| Error::io_with_source(dir.display().to_string(), format!("cannot list: {e}"), e);
        for entry in std::fs::read_dir(&dir).map_err(dir_err)? {
            let entry = entry.map_err(dir_err)?;
            let path = entry.path();
            let kind = entry.file_type().map_err(dir_err)?;
            // A link is listed when it leads to a file; one to a directory is not followed.
            let is_file = kind.is_file() || (kind.is_symlink() && path.is_file());
            let file_name = entry.file_name();
            if !(kind.is_dir() || is_file && is_image(&file_name.to_string_lossy())) {
                continue;
            }
            let Some(file_name) = file_name.to_str() else {
                return Err(Error::Io {
                    path: path.display().to_string(),
                    message: "the name is not valid UTF-8, which a pairs file (text) cannot hold; rename it".into(),
                });
            };
            let rel = if rel.is_empty() { file_name.to_string() } else { format!("{rel}/{file_name}") };
            if kind.is_dir() {
                pending.push((path, rel));
                continue;
            }
            check_image_name(&rel).map_err(|why| Error::Io {
                path: path.display().to_string(),
                message: format!("cannot be written in a pairs file: {why}; rename it"),
            })?;
            names.push(rel);
        }
    }
    names.sort_unstable();
    Ok(names)
}

/// The image paths of a list file, in order (see the module docs).
fn list_images(list: &Path) -> Result<Vec<String>, Error> {
    let src = list.display().to_string();
    let bytes = read(list, TEXT)?;
    let text = String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        Error::format(&src, format!("not UTF-8 text (byte {at}); expected one image path per line"))
    })?;
    let mut names = Vec::new();
    let mut first_line = HashMap::new();
    for (i, raw) in strip_bom(&text).lines().enumerate() {
        let name = raw.trim();
        if name.is_empty() || name.starts_with('#') {
            continue;
        }
        let bad = |why: String| Error::format(&src, format!("line {}: {why}", i + 1));
        check_image_name(name).map_err(|why| {
            bad(format!("{why}; a list holds one image path per line (hloc's lists with intrinsics after the name are not read)"))
        })?;
        if let Some(first) = first_line.insert(name, i + 1) {
            return Err(bad(format!("\"{}\" is listed already on line {first}; each image once", clip(name))));
        }
        names.push(name.to_string());
    }
    Ok(names)
}
