//! Sharded runs, as a cluster scheduler fans them out: shards run one after another into one output
//! tree equal one unsharded run byte for byte; a shard cut short and rerun completes exactly; the
//! scheduler's variables pick the same shard as the flag; merged eval confusion files equal the
//! unsharded scores; a missing shard is refused at merge.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use common::{contract, packed_grid};
use std::collections::BTreeMap;
use std::fs;
use std::path::Path;
use std::process::{Command, Output};

const GRID_LEN: usize = 16 * 16 * 8;

fn lmsc(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"));
    for k in [
        "JOB_COMPLETION_INDEX",
        "LMSC_SHARDS",
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_ARRAY_TASK_MIN",
    ] {
        cmd.env_remove(k);
    }
    let out = cmd.args(args).envs(env.iter().copied()).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// ROOT/sequences/{00,01}/voxels/ with 7 frames each, ground truth beside every input.
fn dataset(root: &Path) {
    for (i, seq) in ["00", "01"].iter().enumerate() {
        let dir = root.join("sequences").join(seq).join("voxels");
        fs::create_dir_all(&dir).unwrap();
        for j in 0..7 {
            let stem = dir.join(format!("{:06}", j * 5));
            fs::write(
                stem.with_extension("bin"),
                packed_grid((i * 7 + j) as u32 + 1),
            )
            .unwrap();
            let gt: Vec<u8> = (0..GRID_LEN)
                .flat_map(|v| {
                    (if (v + j) % 7 == 0 {
                        40u16
                    } else if v % 11 == 0 {
                        50
                    } else {
                        0
                    })
                    .to_le_bytes()
                })
                .collect();
            fs::write(stem.with_extension("label"), gt).unwrap();
            fs::write(stem.with_extension("invalid"), vec![0u8; GRID_LEN / 8]).unwrap();
        }
    }
}

/// Every file under `root` with its bytes.
fn tree(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, fs::read(&p).unwrap());
            }
        }
    }
    out
}

fn run_into(ds: &Path, out: &Path, shard: Option<&str>, env: &[(&str, &str)]) {
    let models = contract();
    let mut args = vec![
        "--models",
        models.to_str().unwrap(),
        "--scale",
        "1_4",
        "--input",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    if let Some(s) = shard {
        args.extend(["--shard", s]);
    }
    lmsc(&args, env);
}

#[test]
fn three_shards_equal_one_run_and_a_cut_short_shard_reruns_exactly() {
    let t = tempfile::tempdir().unwrap();
    let ds = t.path().join("ds");
    dataset(&ds);
    let whole = t.path().join("whole");
    run_into(&ds, &whole, None, &[]);
    let expected = tree(&whole);
    assert_eq!(expected.len(), 14, "{:?}", expected.keys());

    let sharded = t.path().join("sharded");
    let mut per_shard = Vec::new();
    for i in 0..3 {
        let before = tree_or_empty(&sharded).len();
        run_into(&ds, &sharded, Some(&format!("{i}/3")), &[]);
        per_shard.push(tree(&sharded).len() - before);
    }
    assert_eq!(tree(&sharded), expected);
    assert!(
        per_shard.iter().all(|&n| n > 0),
        "a shard took no frame: {per_shard:?}"
    );

    // A shard killed part-way leaves some of its outputs; its rerun writes exactly the rest.
    let victim = sharded.join("sequences/01/predictions");
    let mut removed = 0;
    for e in fs::read_dir(&victim).unwrap().flatten().take(2) {
        fs::remove_file(e.path()).unwrap();
        removed += 1;
    }
    assert_eq!(removed, 2);
    for i in 0..3 {
        run_into(&ds, &sharded, Some(&format!("{i}/3")), &[]);
    }
    assert_eq!(tree(&sharded), expected);

    // The scheduler's variables pick the shard when no flag is given.
    for (env, flag) in [
        (
            vec![
                ("SLURM_ARRAY_TASK_ID", "1"),
                ("SLURM_ARRAY_TASK_COUNT", "3"),
            ],
            "1/3",
        ),
        (
            vec![("JOB_COMPLETION_INDEX", "2"), ("LMSC_SHARDS", "3")],
            "2/3",
        ),
    ] {
        let (a, b) = (
            t.path().join(format!("env{flag}").replace('/', "_")),
            t.path().join("flag"),
        );
        let _ = fs::remove_dir_all(&b);
        run_into(&ds, &a, None, &env);
        run_into(&ds, &b, Some(flag), &[]);
        assert_eq!(tree(&a), tree(&b), "{env:?}");
    }
}

fn tree_or_empty(p: &Path) -> BTreeMap<String, Vec<u8>> {
    if p.exists() {
        tree(p)
    } else {
        BTreeMap::new()
    }
}

#[test]
fn merged_shard_scores_equal_the_unsharded_scores() {
    let t = tempfile::tempdir().unwrap();
    let ds = t.path().join("ds");
    dataset(&ds);
    let pred = t.path().join("pred");
    run_into(&ds, &pred, None, &[]);
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--data",
            ds.to_str().unwrap(),
            "--predictions",
            pred.to_str().unwrap(),
            "--sequences",
            "00,01",
            "--grid",
            "16x16x8",
            "--scale",
            "1_4",
            "--json",
        ];
        args.extend(extra);
        String::from_utf8_lossy(&lmsc(&args, &[]).stdout).into_owned()
    };
    let whole = eval(&[]);
    let files: Vec<String> = (0..3)
        .map(|i| {
            let f = t.path().join(format!("conf_{i}.json"));
            eval(&[
                "--shard",
                &format!("{i}/3"),
                "--confusion",
                f.to_str().unwrap(),
            ]);
            f.to_str().unwrap().to_string()
        })
        .collect();
    let mut args = vec!["eval", "--json", "--merge"];
    args.extend(files.iter().map(|s| s.as_str()));
    let merged = String::from_utf8_lossy(&lmsc(&args, &[]).stdout).into_owned();
    assert_eq!(merged, whole);

    // Two of three shards are not the dataset.
    let out = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(["eval", "--merge", &files[0], &files[2]])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("missing 1/3"),
        "{err}"
    );
}

fn repo() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Slurm array script's body, run once per array index with the variables Slurm would set.
#[test]
fn the_slurm_array_script_covers_the_dataset_once() {
    let t = tempfile::tempdir().unwrap();
    let ds = t.path().join("ds");
    dataset(&ds);
    let whole = t.path().join("whole");
    run_into(&ds, &whole, None, &[]);
    let out = t.path().join("slurm");
    let bin = Path::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .parent()
        .unwrap();
    for id in 10..13 {
        let id = id.to_string();
        let status = Command::new("bash")
            .arg(repo().join("deploy/slurm/lmsc-infer.sbatch"))
            .envs([
                ("LMSC_BIN", bin.to_str().unwrap()),
                ("MODELS", contract().to_str().unwrap()),
                ("DATA", ds.to_str().unwrap()),
                ("OUT", out.to_str().unwrap()),
                ("SCALE", "1_4"),
                ("SLURM_ARRAY_TASK_ID", id.as_str()),
                ("SLURM_ARRAY_TASK_MIN", "10"),
                ("SLURM_ARRAY_TASK_COUNT", "3"),
                ("SLURM_CPUS_PER_TASK", "1"),
            ])
            .env(
                "ORT_DYLIB_PATH",
                std::env::var_os("ORT_DYLIB_PATH").unwrap_or_default(),
            )
            .status()
            .unwrap();
        assert!(status.success(), "array task {id}");
    }
    assert_eq!(tree(&out), tree(&whole));
}

/// Each Kubernetes manifest's LMSC_SHARDS equals its `completions`, and the inference Job's command,
/// pointed at a local tree, run once per completion index, writes exactly the unsharded tree.
#[test]
fn the_kubernetes_indexed_job_covers_the_dataset_once() {
    let field = |text: &str, key: &str| -> String {
        let at = text.find(key).unwrap_or_else(|| panic!("no {key}"));
        text[at + key.len()..]
            .lines()
            .next()
            .unwrap()
            .trim()
            .trim_matches('"')
            .to_string()
    };
    for name in ["infer-job.yaml", "labels-job.yaml"] {
        let text = fs::read_to_string(repo().join("deploy/k8s").join(name)).unwrap();
        let shards = text[text.find("name: LMSC_SHARDS").unwrap()..].to_string();
        assert_eq!(
            field(&text, "completions:"),
            field(&shards, "value:"),
            "{name}"
        );
        assert_eq!(field(&text, "completionMode:"), "Indexed", "{name}");
    }
    let text = fs::read_to_string(repo().join("deploy/k8s/infer-job.yaml")).unwrap();
    let n: usize = field(&text, "completions:").parse().unwrap();
    let command: Vec<String> = text[text.find("command:").unwrap()..text.find("env:").unwrap()]
        .lines()
        .filter_map(|l| l.trim().strip_prefix("- ").map(str::to_string))
        .collect();
    assert!(command[0].ends_with("/lmsc-runtime"), "{command:?}");

    let t = tempfile::tempdir().unwrap();
    let ds = t.path().join("ds");
    dataset(&ds);
    let whole = t.path().join("whole");
    run_into(&ds, &whole, None, &[]);
    let out = t.path().join("k8s");
    let local = |a: &str| {
        a.replace("/shared/lmsc/models", contract().to_str().unwrap())
            .replace("/shared/semantickitti", ds.to_str().unwrap())
            .replace("/shared/lmsc/predictions", out.to_str().unwrap())
            .replace("--scale=1_1", "--scale=1_4")
    };
    let args: Vec<String> = command[1..].iter().map(|a| local(a)).collect();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    for i in 0..n {
        let shards = n.to_string();
        let index = i.to_string();
        lmsc(
            &args,
            &[("JOB_COMPLETION_INDEX", &index), ("LMSC_SHARDS", &shards)],
        );
    }
    assert_eq!(tree(&out), tree(&whole));
}
