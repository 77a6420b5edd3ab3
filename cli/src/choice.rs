//! `--help` lists the choices of the library's enums (scales, kernels, levels, releases) while the
//! library itself stays free of clap: each enum gets its possible values here, and one parser turns a
//! matching spelling back into the value.

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use lmsc_runtime::engine::{Gate, Kernels, Optimization, Verify};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::input::InputKind;
use std::ffi::OsStr;
use std::marker::PhantomData;

/// A library enum offered on the command line.
pub trait Choice: Copy + Send + Sync + 'static {
    /// Every value, in the order `--help` lists them.
    fn choices() -> &'static [Self];
    /// Its spelling, accepted aliases and a line of help.
    fn possible_value(self) -> PossibleValue;
}

/// The value parser of a [`Choice`]: `#[arg(value_parser = choice::<Kernels>())]`.
pub fn choice<T: Choice>() -> ChoiceParser<T> {
    ChoiceParser(PhantomData)
}

#[derive(Clone, Copy)]
pub struct ChoiceParser<T>(PhantomData<T>);

impl<T: Choice> TypedValueParser for ChoiceParser<T> {
    type Value = T;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<T, clap::Error> {
        // clap's own parser gives the usual "invalid value ... [possible values: ...]" error.
        let values = T::choices().iter().map(|c| c.possible_value());
        let name = PossibleValuesParser::new(values).parse_ref(cmd, arg, value)?;
        let ignore_case = arg.is_some_and(clap::Arg::is_ignore_case_set);
        T::choices()
            .iter()
            .copied()
            .find(|c| c.possible_value().matches(&name, ignore_case))
            .ok_or_else(|| clap::Error::new(clap::error::ErrorKind::InvalidValue).with_cmd(cmd))
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        Some(Box::new(T::choices().iter().map(|c| c.possible_value())))
    }
}

/// "1:4" and "4" stay accepted beside "1_4".
impl Choice for Scale {
    fn choices() -> &'static [Self] {
        &Scale::ALL
    }
    fn possible_value(self) -> PossibleValue {
        let aliases: [&'static str; 2] = match self {
            Scale::S1_1 => ["1:1", "1"],
            Scale::S1_2 => ["1:2", "2"],
            Scale::S1_4 => ["1:4", "4"],
            Scale::S1_8 => ["1:8", "8"],
        };
        PossibleValue::new(self.name()).aliases(aliases)
    }
}

/// The capitalised spellings of earlier releases stay accepted.
impl Choice for Optimization {
    fn choices() -> &'static [Self] {
        &Optimization::ALL_LEVELS
    }
    fn possible_value(self) -> PossibleValue {
        let (help, alias) = match self {
            Optimization::Disable => ("no graph rewrites", "Disable"),
            Optimization::Basic => (
                "constant folding, redundant-node removal, simple fusions",
                "Basic",
            ),
            Optimization::Extended => ("plus complex fusions such as Conv+activation", "Extended"),
            Optimization::All => ("plus layout rewrites (NCHWc); hardware-specific", "All"),
        };
        PossibleValue::new(self.name()).help(help).alias(alias)
    }
}

/// `int8` and `ort` stay accepted.
impl Choice for Kernels {
    fn choices() -> &'static [Self] {
        &Kernels::ALL
    }
    fn possible_value(self) -> PossibleValue {
        let p = PossibleValue::new(self.name());
        match self {
            Kernels::Native => p.help(
                "the runtime's stem, encoder and head kernels around ONNX Runtime (AVX2/AVX-512)",
            ),
            Kernels::NativeInt8 => p.alias("int8").help(
                "native, with the ONNX Runtime part in int8 (graphs exported with --calibrate)",
            ),
            Kernels::Onnx => p
                .alias("ort")
                .help("ONNX Runtime end to end, the graph as exported"),
            Kernels::Auto => p.help(
                "per scale, native-int8 where `bench --tune` measured it faster on this CPU (tuning.json), else native",
            ),
        }
    }
}

impl Choice for Verify {
    fn choices() -> &'static [Self] {
        &Verify::ALL
    }
    fn possible_value(self) -> PossibleValue {
        let p = PossibleValue::new(self.name());
        match self {
            Verify::Warn => p.help("open an unverified graph with a notice on stderr"),
            Verify::Strict => {
                p.help("refuse a graph whose sha256 no manifest.json records (and --no-verify)")
            }
        }
    }
}

impl Choice for Gate {
    fn choices() -> &'static [Self] {
        &Gate::ALL
    }
    fn possible_value(self) -> PossibleValue {
        let p = PossibleValue::new(self.name());
        match self {
            Gate::Off => p.help("compute every voxel of the 1:1 head (the exact path)"),
            Gate::On => {
                p.help("compute the 1:1 head only near what the coarse heads or the scan see")
            }
            Gate::Auto => p.help("on where the bench measured it faster (AVX2 so far)"),
        }
    }
}

/// "1.0", "1", "V1.1" ... stay accepted.
impl Choice for Release {
    fn choices() -> &'static [Self] {
        &[Release::V1_1, Release::V1_0]
    }
    fn possible_value(self) -> PossibleValue {
        match self {
            Release::V1_0 => PossibleValue::new("v1.0")
                .aliases(["V1.0", "1.0", "1", "v1", "V1"])
                .help("the original 2019 files, one voxel too high in z"),
            Release::V1_1 => PossibleValue::new("v1.1")
                .aliases(["V1.1", "1.1"])
                .help("the fixed release (2020) and everything this project writes"),
        }
    }
}

impl Choice for InputKind {
    fn choices() -> &'static [Self] {
        &InputKind::ALL
    }
    fn possible_value(self) -> PossibleValue {
        PossibleValue::new(self.name()).help(match self {
            InputKind::Auto => {
                "Decide per file: `.npy` is a grid; a `.bin` under `voxels/` or `velodyne/` follows its \
                 folder, otherwise its size decides (exactly X*Y*Z/8 bytes = packed voxels, else a \
                 multiple of 16 = scan)"
            }
            InputKind::Voxels => "Bit-packed occupancy `.bin` (262,144 bytes for 256x256x32)",
            InputKind::Velodyne => {
                "KITTI scan `.bin`: f32 x, y, z, intensity per point; voxelized first (any point \
                 occupies its voxel; NaN/inf points are skipped and counted in the summary)"
            }
            InputKind::Npy => "`.npy` uint8 grid [X, Y, Z] or [1, X, Y, Z] of 0/1",
            InputKind::Pcd => {
                "PCL `.pcd` point cloud (ASCII, binary or binary_compressed; x, y, z), voxelized like a \
                 scan"
            }
        })
    }
}
