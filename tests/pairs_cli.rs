//! `openglue pairs` through the built binary: the exhaustive and sequential pairings (with and
//! without `--loop`) against their definitions, directory search and list order, errors, and a
//! round trip through the pairs parser and `openglue match-pairs`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use openglue::pipeline::pairs::parse_pairs;

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(rel)
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-pairs-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn pairs(args: &[&str], input: &Path) -> Output {
    bin().arg("pairs").args(args).arg(input).output().unwrap()
}

/// The lines of a successful run's stdout.
fn lines(o: &Output) -> Vec<String> {
    assert!(o.status.success(), "exit {:?}: {}", o.status, String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout.clone()).unwrap();
    assert!(text.is_empty() || text.ends_with('\n'), "{text:?}");
    text.lines().map(str::to_string).collect()
}

/// A failed run's error: exit status 1, one `error:` line naming `needle`.
fn fails(o: &Output, needle: &str) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.starts_with("error: ") && err.contains(needle), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(o.stdout.is_empty());
    err
}

fn touch(dir: &Path, rel: &str) {
    let p = dir.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, b"not decoded by pairs").unwrap();
}

fn list_file(d: &Path, names: &[String]) -> PathBuf {
    let p = d.join("list.txt");
    std::fs::write(&p, names.join("\n") + "\n").unwrap();
    p
}

fn names(n: usize) -> Vec<String> {
    // In reverse byte order, so that the order kept is the order given, not a sorted one.
    (0..n).map(|i| format!("img{:02}.png", n - 1 - i)).collect()
}

/// The sequential pairing by its definition: `(i, j)` within `window` forward steps, or within
/// `window` steps either way around the ring; as unordered index pairs.
fn sequential_definition(n: usize, window: usize, wrap: bool) -> BTreeSet<(usize, usize)> {
    let mut set = BTreeSet::new();
    for i in 0..n {
        for j in i + 1..n {
            let d = if wrap { (j - i).min(n + i - j) } else { j - i };
            if d <= window {
                set.insert((i, j));
            }
        }
    }
    set
}

/// Output lines as index pairs into `names`, checking that every name is one of them.
fn indices(lines: &[String], names: &[String]) -> Vec<(usize, usize)> {
    let at = |s: &str| names.iter().position(|n| n == s).unwrap_or_else(|| panic!("{s} is not an input name"));
    lines
        .iter()
        .map(|l| {
            let t: Vec<&str> = l.split(' ').collect();
            assert_eq!(t.len(), 2, "{l:?}");
            (at(t[0]), at(t[1]))
        })
        .collect()
}

#[test]
fn exhaustive_writes_every_pair_once_in_list_order() {
    let d = tmpdir("exhaustive");
    for n in [2, 5, 9] {
        let names = names(n);
        let got = indices(&lines(&pairs(&["exhaustive"], &list_file(&d, &names))), &names);
        assert_eq!(got.len(), n * (n - 1) / 2);
        let expected: Vec<_> = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect();
        assert_eq!(got, expected, "n = {n}");
    }
}

#[test]
fn sequential_pairs_each_image_with_the_next_window_images_and_loop_wraps_around() {
    let d = tmpdir("sequential");
    for (n, window) in [(7, 2), (7, 3), (6, 3), (5, 10), (4, 1)] {
        let names = names(n);
        let list = list_file(&d, &names);
        let w = window.to_string();
        for wrap in [false, true] {
            let mut args = vec!["sequential", "--window", &w];
            if wrap {
                args.push("--loop");
            }
            let got = indices(&lines(&pairs(&args, &list)), &names);
            let unordered: BTreeSet<_> = got.iter().map(|&(i, j)| (i.min(j), i.max(j))).collect();
            assert_eq!(unordered.len(), got.len(), "n={n} window={window} loop={wrap}: a pair repeats");
            assert_eq!(unordered, sequential_definition(n, window, wrap), "n={n} window={window} loop={wrap}");
            // Ordered by the first image, then by the step forward (around the ring with --loop).
            let step = |&(i, j): &(usize, usize)| (i, (j + n - i) % n);
            let mut sorted = got.clone();
            sorted.sort_by_key(step);
            assert_eq!(got, sorted, "n={n} window={window} loop={wrap}");
            if !wrap {
                assert!(got.iter().all(|&(i, j)| i < j));
            }
        }
    }
    // The default window is hloc's 10: of 12 images' 66 pairs, only the one 11 steps apart is left out.
    let names = names(12);
    let got = lines(&pairs(&["sequential"], &list_file(&d, &names)));
    assert_eq!(got.len(), sequential_definition(12, 10, false).len());
}

#[test]
fn a_directory_is_searched_recursively_and_written_relative_and_sorted() {
    let d = tmpdir("dir");
    let img = d.join("images");
    let images = ["b.PNG", "a/z.jpeg", "a/deep/er/y.Tif", "c.JPG", "d.pgm", "e.ppm", "f.pnm", "g.tiff"];
    for rel in images {
        touch(&img, rel);
    }
    for rel in ["notes.txt", "a/raw.cr2", "a/deep/png", "h.png.bak"] {
        touch(&img, rel);
    }
    let got = lines(&pairs(&["sequential", "--window", "1"], &img));
    let mut expected = images;
    expected.sort_unstable(); // byte order of the relative paths
    assert_eq!(expected[..2], ["a/deep/er/y.Tif", "a/z.jpeg"]);
    let want: Vec<String> = expected.windows(2).map(|w| format!("{} {}", w[0], w[1])).collect();
    assert_eq!(got, want);
    // A list is not sorted: its order is kept, comments, blank lines and a BOM skipped.
    let list = d.join("list.txt");
    std::fs::write(&list, "\u{feff}# frames\nz.png\n\n  y.png  \r\n#x.png\na/w.png\n").unwrap();
    let got = lines(&pairs(&["sequential", "--window", "1"], &list));
    assert_eq!(got, ["z.png y.png", "y.png a/w.png"]);
}

#[test]
fn bad_inputs_are_errors_naming_them() {
    let d = tmpdir("errors");
    fails(&pairs(&["exhaustive"], &d.join("missing")), "does not exist");
    let empty = d.join("empty");
    touch(&empty, "sub/readme.txt");
    fails(&pairs(&["exhaustive"], &empty), "no images were found");
    let list = d.join("comments.txt");
    std::fs::write(&list, "# nothing\n\n").unwrap();
    fails(&pairs(&["sequential"], &list), "no images were found");
    let ok = d.join("ok");
    touch(&ok, "a.png");
    touch(&ok, "b.png");
    fails(&pairs(&["sequential", "--window", "0"], &ok), "--window");
    let spaced = d.join("spaced");
    touch(&spaced, "a.png");
    touch(&spaced, "sub dir/b.png");
    fails(&pairs(&["exhaustive"], &spaced), "white space");
    for (text, needle) in [
        ("a.png\nb c.png\n", "line 2"),
        ("a.png\nb\tc.png\n", "line 2"),
        ("a.png\nb.png\na.png\n", "line 3: \"a.png\" is listed already on line 1"),
    ] {
        std::fs::write(&list, text).unwrap();
        fails(&pairs(&["exhaustive"], &list), needle);
    }
    std::fs::write(&list, b"a.png\n\xff.png\n").unwrap();
    fails(&pairs(&["exhaustive"], &list), "UTF-8");
    // One image: no pairs, not an error.
    let one = d.join("one");
    touch(&one, "a.png");
    let o = pairs(&["exhaustive"], &one);
    assert_eq!(lines(&o), Vec::<String>::new());
    assert!(String::from_utf8_lossy(&o.stderr).contains("note:"));
}

#[test]
fn output_goes_to_a_file_through_the_checked_write() {
    let d = tmpdir("output");
    let img = d.join("img");
    for rel in ["a.png", "b.png", "c.png"] {
        touch(&img, rel);
    }
    let out = d.join("pairs.txt");
    let o = bin().args(["pairs", "exhaustive"]).arg(&img).arg("--output").arg(&out).output().unwrap();
    assert_eq!(lines(&o), Vec::<String>::new());
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "a.png b.png\na.png c.png\nb.png c.png\n");
    let o = bin().args(["pairs", "exhaustive"]).arg(&img).arg("--output").arg(d.join("no/such/dir/p.txt")).output();
    fails(&o.unwrap(), "does not exist");
}

#[test]
fn the_output_parses_and_match_pairs_runs_on_it() {
    let d = tmpdir("roundtrip");
    let img = d.join("img");
    let src = image::open(fixture("match/coffee_a.jpg")).unwrap().to_rgb8();
    std::fs::create_dir_all(img.join("sub")).unwrap();
    for (k, rel) in ["a.png", "sub/b.jpg", "sub/c.png", "d.png"].iter().enumerate() {
        let k = k as u32;
        image::imageops::crop_imm(&src, 130 + 15 * k, 90 + 10 * k, 200, 150).to_image().save(img.join(rel)).unwrap();
    }
    let pairs_file = d.join("pairs.txt");
    for args in [&["exhaustive"][..], &["sequential", "--window", "1", "--loop"][..]] {
        let o = bin().arg("pairs").args(args).arg(&img).arg("-o").arg(&pairs_file).output().unwrap();
        lines(&o);
        let text = std::fs::read_to_string(&pairs_file).unwrap();
        let parsed = parse_pairs(&text, "pairs.txt").unwrap();
        let images: BTreeSet<&str> = parsed.iter().flat_map(|p| [p.image0.as_str(), p.image1.as_str()]).collect();
        assert_eq!(images.into_iter().collect::<Vec<_>>(), ["a.png", "d.png", "sub/b.jpg", "sub/c.png"]);
        assert_eq!(parsed.len(), if args[0] == "exhaustive" { 6 } else { 4 });
        assert!(parsed.iter().all(|p| p.gt.is_none() && p.image0 != p.image1));
    }
    let out = d.join("out");
    let o = bin()
        .arg("match-pairs")
        .arg(&pairs_file)
        .arg("--image-dir")
        .arg(&img)
        .arg("--output")
        .arg(&out)
        .args(["--max-keypoints", "128"])
        .output()
        .unwrap();
    assert!(o.status.success(), "exit {:?}: {}", o.status, String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(
        (summary["pairs"].as_u64(), summary["matched"].as_u64(), summary["failed"].as_u64()),
        (Some(4), Some(4), Some(0))
    );
}
