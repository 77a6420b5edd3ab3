//! The exporter's side of `manifest.json`; the type itself lives in `lmsc_runtime::manifest`, which
//! both writes and reads it.

pub use lmsc_runtime::manifest::{
    sha256_hex, Manifest, ManifestGraph, MANIFEST_FORMAT, MANIFEST_NAME,
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_known_input() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
