//! What the `openglue` binary writes, and what it reads, under hostile paths: outputs that are
//! symbolic links, FIFOs, hard links of inputs or the same file twice are refused and left as they
//! were; a failing run changes no existing output; device and oversized inputs are clear errors;
//! a `--viz` of one very wide and one very tall image is drawn, never aborts.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-outputs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `cmd`, killing it after 60 s: a run that blocks (on a FIFO, say) fails the test instead of hanging it.
fn run(cmd: &mut Command) -> Output {
    let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("openglue did not finish within 60 s: {cmd:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn fails_with(o: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "expected exit status 1, stderr: {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks '{n}': {err}");
    }
}

fn succeeds(o: &Output) {
    assert!(o.status.success(), "exit {:?}: {}", o.status, String::from_utf8_lossy(&o.stderr));
}

/// The small fixture case `match-features` runs in milliseconds.
fn case() -> PathBuf {
    fixtures().join("matcher/single_m1_n20")
}

/// `openglue match-features` on the small case with `features0` and extra flags (outputs included).
fn match_features(features0: &Path, extra: &[&std::ffi::OsStr]) -> Output {
    let c = case();
    run(bin()
        .arg("match-features")
        .arg("--weights")
        .arg(c.join("model.safetensors"))
        .arg("--features0")
        .arg(features0)
        .arg("--features1")
        .arg(c.join("features1.safetensors"))
        .args(extra))
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

/// Two small crops of the coffee photo (a real pair the embedded model matches quickly).
fn small_images(d: &Path) -> (PathBuf, PathBuf) {
    let src = image::open(fixtures().join("match/coffee_a.jpg")).unwrap().to_rgb8();
    let a = d.join("a.png");
    image::imageops::crop_imm(&src, 150, 100, 240, 160).to_image().save(&a).unwrap();
    let b = d.join("b.png");
    image::imageops::crop_imm(&src, 160, 110, 220, 150).to_image().save(&b).unwrap();
    (a, b)
}

fn match_images(a: &Path, b: &Path, output: &Path, viz: &Path) -> Output {
    run(bin().arg("match").arg(a).arg(b).args(["--max-keypoints", "128", "--output"]).arg(output).arg("--viz").arg(viz))
}

/// The names in `d` that look like temporary files.
fn temp_files(d: &Path) -> Vec<String> {
    std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect()
}

#[cfg(unix)]
#[test]
fn an_output_that_is_a_symbolic_link_is_refused_and_left_alone() {
    let d = tmpdir("symlink");
    let target = d.join("target.json");
    std::fs::write(&target, b"users data").unwrap();
    let link = d.join("link.json");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let o = match_features(&case().join("features0.safetensors"), &[os("--output"), link.as_os_str()]);
    fails_with(&o, &["link.json", "--output", "symbolic link"]);
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert_eq!(std::fs::read_link(&link).unwrap(), target);
    assert_eq!(std::fs::read(&target).unwrap(), b"users data");

    // A dangling link is refused too (replacing it would lose the link, following it would write
    // wherever it points).
    let dangling = d.join("dangling.json");
    std::os::unix::fs::symlink(d.join("nowhere.json"), &dangling).unwrap();
    let scores = d.join("s.safetensors");
    let o = match_features(
        &case().join("features0.safetensors"),
        &[os("--output"), d.join("m.json").as_os_str(), os("--dump-scores"), dangling.as_os_str()],
    );
    fails_with(&o, &["dangling.json", "--dump-scores", "symbolic link"]);
    assert!(std::fs::symlink_metadata(&dangling).unwrap().file_type().is_symlink());
    assert!(!d.join("nowhere.json").exists() && !d.join("m.json").exists() && !scores.exists());
    assert!(temp_files(&d).is_empty(), "{:?}", temp_files(&d));
}

#[cfg(unix)]
#[test]
fn an_output_or_input_that_is_a_fifo_is_refused_without_blocking() {
    let d = tmpdir("fifo");
    let fifo = d.join("pipe");
    let made = Command::new("mkfifo").arg(&fifo).status().expect("mkfifo runs");
    assert!(made.success());
    // `run` kills a process that blocks: opening a FIFO to read or write waits for the other end.
    let o = match_features(&case().join("features0.safetensors"), &[os("--output"), fifo.as_os_str()]);
    fails_with(&o, &["pipe", "--output", "FIFO"]);
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());

    let out = d.join("m.json");
    let o = match_features(&fifo, &[os("--output"), out.as_os_str()]);
    fails_with(&o, &["pipe", "cannot read", "FIFO"]);
    assert!(!out.exists());
    let o = run(bin().args(["estimate", "homography", "--input"]).arg(&fifo).arg("--output").arg(&out));
    fails_with(&o, &["pipe", "cannot read", "FIFO"]);
}

#[cfg(unix)]
#[test]
fn an_output_that_is_a_hard_link_of_an_input_is_refused() {
    let d = tmpdir("hardlink");
    let input = d.join("features0.safetensors");
    std::fs::copy(case().join("features0.safetensors"), &input).unwrap();
    let before = std::fs::read(&input).unwrap();
    let link = d.join("m.json");
    std::fs::hard_link(&input, &link).unwrap();
    let o = match_features(&input, &[os("--output"), link.as_os_str()]);
    fails_with(&o, &["m.json", "--output", "also an input"]);
    assert_eq!(std::fs::read(&input).unwrap(), before);
    assert_eq!(std::fs::read(&link).unwrap(), before);

    // An input given through a symbolic link, the output naming the file itself.
    let via = d.join("via-link.safetensors");
    std::os::unix::fs::symlink(&input, &via).unwrap();
    let o = match_features(&via, &[os("--output"), input.as_os_str()]);
    fails_with(&o, &["--output", "also an input"]);
    assert_eq!(std::fs::read(&input).unwrap(), before);

    // Two outputs that are hard links of one file.
    std::fs::remove_file(&link).unwrap();
    let (x, y) = (d.join("x.json"), d.join("y.safetensors"));
    std::fs::write(&x, b"users data").unwrap();
    std::fs::hard_link(&x, &y).unwrap();
    let o = match_features(
        &case().join("features0.safetensors"),
        &[os("--output"), x.as_os_str(), os("--dump-scores"), y.as_os_str()],
    );
    fails_with(&o, &["--output and --dump-scores name the same file"]);
    assert_eq!(std::fs::read(&x).unwrap(), b"users data");
}

#[test]
fn two_outputs_naming_the_same_file_are_refused() {
    let d = tmpdir("same");
    let f0 = case().join("features0.safetensors");
    let x = d.join("x.json");
    let o = match_features(&f0, &[os("--output"), x.as_os_str(), os("--dump-scores"), x.as_os_str()]);
    fails_with(&o, &["x.json", "--output and --dump-scores name the same file"]);
    assert!(!x.exists());
    // The same file spelled another way.
    std::fs::create_dir(d.join("sub")).unwrap();
    let other = d.join("sub").join("..").join(".").join("x.json");
    let o = match_features(&f0, &[os("--output"), x.as_os_str(), os("--dump-scores"), other.as_os_str()]);
    fails_with(&o, &["--output and --dump-scores name the same file"]);
    assert!(!x.exists());
    // Different files: both written, no temporary file left.
    let s = d.join("s.safetensors");
    succeeds(&match_features(&f0, &[os("--output"), x.as_os_str(), os("--dump-scores"), s.as_os_str()]));
    assert!(x.is_file() && s.is_file());
    assert!(temp_files(&d).is_empty(), "{:?}", temp_files(&d));

    // `match --output X --viz X`.
    let (a, b) = small_images(&d);
    let m = d.join("m.json");
    std::fs::write(&m, b"users data").unwrap();
    fails_with(&match_images(&a, &b, &m, &m), &["m.json", "--output and --viz name the same file"]);
    assert_eq!(std::fs::read(&m).unwrap(), b"users data");
}

#[test]
fn a_failing_run_leaves_existing_outputs_alone() {
    let d = tmpdir("failing");
    let (a, b) = small_images(&d);
    let viz = d.join("m.png");
    std::fs::write(&viz, b"the previous picture").unwrap();
    let scores = d.join("s.safetensors");
    std::fs::write(&scores, b"the previous scores").unwrap();
    let f0 = case().join("features0.safetensors");

    // The output's directory does not exist: refused before any work.
    let nowhere = d.join("no-such-dir").join("m.json");
    fails_with(&match_images(&a, &b, &nowhere, &viz), &["no-such-dir", "--output", "does not exist"]);
    let o = match_features(&f0, &[os("--output"), nowhere.as_os_str(), os("--dump-scores"), scores.as_os_str()]);
    fails_with(&o, &["no-such-dir", "does not exist"]);
    // Its "directory" is a regular file.
    let under_file = d.join("a.png").join("m.json");
    fails_with(&match_images(&a, &b, &under_file, &viz), &["--output", "not a directory"]);

    // The output cannot be created although every check passed (a directory that takes no new
    // files even for root): the viz has been staged by then, and must not be renamed into place.
    #[cfg(target_os = "linux")]
    {
        let proc_file = Path::new("/proc/openglue-cli-outputs-test.json");
        fails_with(&match_images(&a, &b, proc_file, &viz), &["cannot write --output"]);
        let o = match_features(&f0, &[os("--output"), proc_file.as_os_str(), os("--dump-scores"), scores.as_os_str()]);
        fails_with(&o, &["cannot write --output"]);
    }
    // A read-only directory (which root may write to regardless: then this case is skipped).
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let ro = d.join("read-only");
        std::fs::create_dir(&ro).unwrap();
        std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).unwrap();
        if std::fs::write(ro.join("probe"), b"").is_err() {
            fails_with(&match_images(&a, &b, &ro.join("m.json"), &viz), &["read-only", "cannot write --output"]);
        }
        std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    assert_eq!(std::fs::read(&viz).unwrap(), b"the previous picture");
    assert_eq!(std::fs::read(&scores).unwrap(), b"the previous scores");
    assert!(temp_files(&d).is_empty(), "{:?}", temp_files(&d));

    // The same run with a writable output replaces both.
    let m = d.join("m.json");
    succeeds(&match_images(&a, &b, &m, &viz));
    assert!(image::open(&viz).is_ok());
    assert!(m.is_file());
    assert!(temp_files(&d).is_empty(), "{:?}", temp_files(&d));
}

#[test]
fn device_and_oversized_inputs_are_clear_errors() {
    let d = tmpdir("inputs");
    let out = d.join("m.json");
    #[cfg(unix)]
    {
        let zero = Path::new("/dev/zero");
        let t = Instant::now();
        fails_with(&match_features(zero, &[os("--output"), out.as_os_str()]), &["/dev/zero", "character device"]);
        let o = run(bin().arg("match").arg(zero).arg(fixtures().join("match/coffee_a.jpg")).arg("--output").arg(&out));
        fails_with(&o, &["/dev/zero", "character device"]);
        let o = run(bin().args(["match-features", "--weights", "/dev/zero", "--features0"]).args([
            case().join("features0.safetensors"),
            "--features1".into(),
            case().join("features1.safetensors"),
            "--output".into(),
            out.clone(),
        ]));
        fails_with(&o, &["/dev/zero", "character device"]);
        let o = run(bin().args(["estimate", "fundamental", "--input", "/dev/zero", "--output"]).arg(&out));
        fails_with(&o, &["/dev/zero", "character device"]);
        assert!(t.elapsed() < Duration::from_secs(30), "took {:?}", t.elapsed());
    }
    // A directory as input.
    let o = run(bin().args(["estimate", "fundamental", "--input"]).arg(&d).arg("--output").arg(&out));
    fails_with(&o, &["cannot read", "directory"]);
    // A sparse file just over the 1 GiB limit of text inputs is refused from its size, unread.
    let big = d.join("big.csv");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len((1 << 30) + 1).unwrap();
    drop(f);
    let t = Instant::now();
    let o = run(bin().args(["estimate", "fundamental", "--input"]).arg(&big).arg("--output").arg(&out));
    fails_with(&o, &["big.csv", "1073741825 bytes", "limit of 1073741824 bytes (1 GiB)"]);
    assert!(t.elapsed() < Duration::from_secs(30), "took {:?}", t.elapsed());
    std::fs::remove_file(&big).unwrap();
    assert!(!out.exists());
}

#[test]
fn viz_of_a_very_wide_and_a_very_tall_image_is_drawn_scaled_down() {
    let d = tmpdir("viz");
    // Each image is 2 000 000 pixels, within --max-pixels; side by side at full size they would
    // need a 1 000 002 × 1 000 000 canvas (3 TB).
    let (w, h) = (1_000_000u32, 2u32);
    let wide = d.join("wide.png");
    image::GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 7 + y * 13) % 256) as u8])).save(&wide).unwrap();
    let tall = d.join("tall.png");
    image::GrayImage::from_fn(h, w, |x, y| image::Luma([((x * 13 + y * 7) % 256) as u8])).save(&tall).unwrap();
    let out = d.join("m.json");
    let viz = d.join("m.png");
    let o = run(bin().arg("match").arg(&wide).arg(&tall).arg("--output").arg(&out).arg("--viz").arg(&viz));
    assert!(o.status.code().is_some(), "killed by a signal: {:?}", o.status);
    succeeds(&o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("--viz drawn at scale"), "{stderr}");
    let png = image::open(&viz).unwrap();
    let pixels = png.width() as u64 * png.height() as u64;
    assert!(pixels <= 64_000_000, "{}×{}", png.width(), png.height());
    // Both images keep their shape: the canvas is about as wide as it is tall.
    assert!(png.width() > 1000 && png.height() > 1000, "{}×{}", png.width(), png.height());
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(r["image_size0"], serde_json::json!([w, h]), "{r}");
}

#[cfg(unix)]
#[test]
fn match_pairs_never_writes_through_a_fifo_or_a_link() {
    let d = tmpdir("pairs");
    let images = d.join("images");
    std::fs::create_dir(&images).unwrap();
    small_images(&images);
    let pairs = d.join("pairs.txt");
    std::fs::write(&pairs, "a.png b.png\n").unwrap();
    let out = d.join("out");
    std::fs::create_dir(&out).unwrap();
    let match_pairs = || {
        run(bin()
            .arg("match-pairs")
            .arg(&pairs)
            .arg("--image-dir")
            .arg(&images)
            .args(["--max-keypoints", "128", "--output"])
            .arg(&out))
    };
    // The pair's result file (named as `openglue match-pairs` documents) is a FIFO.
    let h = openglue::pipeline::fnv1a64(b"a.png\nb.png");
    let result = out.join(format!("a_b_{h:016x}.json"));
    let made = Command::new("mkfifo").arg(&result).status().expect("mkfifo runs");
    assert!(made.success());
    let o = match_pairs();
    fails_with(&o, &["1 of 1 pairs failed", "FIFO"]);
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::symlink_metadata(&result).unwrap().file_type().is_fifo());
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["failed"], 1);
    assert!(summary["failures"][0]["error"].as_str().unwrap().contains("FIFO"), "{summary}");

    // summary.json a symbolic link to the pairs file: refused before any work, the pairs file kept.
    std::fs::remove_file(out.join("summary.json")).unwrap();
    std::os::unix::fs::symlink(&pairs, out.join("summary.json")).unwrap();
    let o = match_pairs();
    fails_with(&o, &["summary.json", "symbolic link"]);
    assert_eq!(std::fs::read(&pairs).unwrap(), b"a.png b.png\n");
    assert!(temp_files(&out).is_empty(), "{:?}", temp_files(&out));
}
