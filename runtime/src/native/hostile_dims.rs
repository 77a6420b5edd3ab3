//! Absurd dims and mismatched buffers through the kernels' safe constructors and calls: each is a
//! typed error, never a panic, an abort or a buffer shorter than its dims (issue 39).
//!
//! Before these checks the sizes were unchecked products: in a release build (no overflow checks)
//! `Plane::zeros(8, 6148914691236517207, 4)` wrapped to a 176-float buffer, `Deconv::out_len` of that
//! height wrapped to 7, and `Deconv::run` into a `[8, 7, 14]` plane read 8 floats past the buffer in
//! `unsafe` code (found by a search over the wrapped sizes; `overflow_case` below).

use super::conv2d::{Conv2d, Outputs};
use super::deconv::Deconv;
use super::encoder::Conv3x3;
use super::head::tests::weights as head_weights;
use super::head::Head;
use super::plane::Plane;
use super::simd::Isa;
use super::stem::Stem;
use super::ConvWeights;
use crate::Error;

const HUGE: usize = u32::MAX as usize;

fn is_invalid<T>(r: crate::Result<T>, what: &str) -> Error {
    match r {
        Ok(_) => panic!("{what}: accepted"),
        Err(e) => {
            assert!(
                matches!(e, Error::InvalidInput(_) | Error::ModelRejected(_)),
                "{what}: {e:?}"
            );
            e
        }
    }
}

fn conv2d_weights(cout: usize, cin: usize) -> ConvWeights {
    ConvWeights {
        shape: vec![cout, cin, 3, 3],
        weight: vec![0.1; cout * cin * 9],
        bias: vec![0.0; cout],
    }
}

#[test]
fn planes_whose_size_overflows_are_refused() {
    for (c, nx, ny) in [
        (usize::MAX, 2, 2),
        (1 << 62, 2, 2),
        (8, usize::MAX, 4),
        (8, 4, usize::MAX - 1),
        (8, HUGE, HUGE),
        (8, 6148914691236517207, 4),
    ] {
        let e = is_invalid(Plane::zeros(c, nx, ny), "plane");
        assert!(e.to_string().contains("plane"), "{e}");
    }
    // A plane that is made holds exactly what its dims say.
    for (c, nx, ny) in [(1, 1, 1), (8, 3, 5), (0, 4, 4), (3, 0, 0)] {
        let p = Plane::zeros(c, nx, ny).unwrap();
        assert_eq!(p.data().len(), (nx + 2) * (ny + 2) * c);
        assert_eq!(p.dims(), [c, nx, ny]);
    }
}

/// Representable but not allocatable (2 EiB): an error, not an abort.
#[test]
#[cfg_attr(miri, ignore = "Miri stops at an allocation it cannot make")]
fn a_plane_no_machine_can_hold_is_an_error() {
    let Err(e) = Plane::zeros(1 << 29, 1 << 14, 1 << 14) else {
        panic!("a 2 EiB plane was allocated");
    };
    assert!(
        e.io_error()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::OutOfMemory)
            || matches!(e, Error::InvalidInput(_)),
        "{e:?}"
    );
}

#[test]
fn overflow_case() {
    // The wrapped sizes that reached an out-of-bounds read: each step is refused now.
    let nx = 6148914691236517207usize;
    let (cin, cout, k, s) = (8, 8, 5, 3);
    let d = Deconv::new(
        &vec![0.5; cin * cout * k * k],
        &vec![0.0; cout],
        [cin, cout, k],
        s,
        0,
        Isa::PORTABLE,
    )
    .unwrap();
    is_invalid(Plane::zeros(8, nx, 4), "wrapped input plane");
    is_invalid(d.out_len(nx), "wrapped output height");
    is_invalid(d.out_len(0), "empty input");
    assert_eq!(d.out_len(4).unwrap(), 14);
}

#[test]
fn weights_that_do_not_match_their_shape_are_refused() {
    let isa = Isa::PORTABLE;
    let mut short = conv2d_weights(8, 8);
    short.weight.pop();
    is_invalid(Conv2d::new(&short, true, isa), "short 2D weights");
    let absurd = ConvWeights {
        shape: vec![usize::MAX, 2, 3, 3],
        weight: vec![0.0; 18],
        bias: vec![],
    };
    is_invalid(Conv2d::new(&absurd, true, isa), "overflowing 2D shape");
    is_invalid(
        Conv3x3::new(&short, &[0.0; 8], isa),
        "short encoder weights",
    );
    let mut stem = conv2d_weights(8, 4);
    stem.weight.pop();
    is_invalid(Stem::new(&stem, 4, isa), "short stem weights");
    // cin * cout * k * k overflows: once it wrapped onto the slice's length.
    is_invalid(
        Deconv::new(&[0.0; 4], &[0.0; 1], [1 << 32, 1, 1 << 16], 2, 0, isa),
        "overflowing transposed convolution",
    );
    assert!(matches!(
        Deconv::new(&vec![0.0; 8 * 200 * 4], &[0.0; 200], [8, 200, 2], 2, 0, isa),
        Err(Error::Unsupported(_))
    ));
}

fn head(dims: [usize; 3], short: bool) -> crate::Result<Head> {
    let mut seed = 3;
    let mut c0 = head_weights(8, 1, &mut seed);
    if short {
        c0.weight.pop();
    }
    let c1: Vec<_> = (0..3).map(|_| head_weights(8, 8, &mut seed)).collect();
    let c2: Vec<_> = (0..3).map(|_| head_weights(8, 8, &mut seed)).collect();
    let cc = head_weights(20, 8, &mut seed);
    Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], Isa::PORTABLE)
}

#[test]
fn heads_whose_grid_overflows_are_refused() {
    for dims in [
        [HUGE, HUGE, HUGE],
        [1 << 22, 1 << 21, 1 << 21],
        [usize::MAX, 1, 1],
        [1, usize::MAX, 1],
        [1, 1, usize::MAX - 2],
        // Fits as voxels, but not as 20 classes of logits.
        [1 << 20, 1 << 20, 1 << 21],
    ] {
        is_invalid(head(dims, false), "head grid");
    }
    is_invalid(head([2, 2, 2], true), "short head weights");
}

#[test]
fn head_buffers_of_the_wrong_size_are_refused() {
    // One block per x row under Miri, where the one head call that succeeds takes minutes.
    let (dims, other) = if cfg!(miri) {
        ([1, 2, 3], [1, 2, 4])
    } else {
        ([2, 3, 4], [2, 3, 5])
    };
    let n: usize = dims.iter().product();
    let h = head(dims, false).unwrap();
    let mut scratch = h.scratch().unwrap();
    let map = vec![0.5; n];
    let mut labels = vec![0u8; n];
    for (m, l) in [(n - 1, n), (n, n + 1), (0, 0)] {
        is_invalid(
            h.run(&map[..m], &mut scratch, &mut vec![0; l], None, None, None),
            "map/labels",
        );
    }
    let mut logits = vec![0.0; 20 * n - 1];
    is_invalid(
        h.run(
            &map,
            &mut scratch,
            &mut labels,
            Some(&mut logits),
            None,
            None,
        ),
        "logits",
    );
    is_invalid(
        h.run(
            &map,
            &mut scratch,
            &mut labels,
            None,
            Some(&[1u8; 3][..]),
            None,
        ),
        "hit mask",
    );
    let other = head(other, false).unwrap();
    let mut wrong = other.scratch().unwrap();
    is_invalid(
        h.run(&map, &mut wrong, &mut labels, None, None, None),
        "scratch of another head",
    );
    for (factor, len) in [(0, 0), (2, 20), (1, 20 * n + 1)] {
        let values = vec![0.0; len];
        let prior = super::head::Prior {
            values: &values,
            factor,
        };
        is_invalid(
            h.run(&map, &mut scratch, &mut labels, None, None, Some(prior)),
            "prior",
        );
    }
    h.run(&map, &mut scratch, &mut labels, None, None, None)
        .unwrap();
}

#[test]
fn plane_copies_of_the_wrong_size_are_refused() {
    let mut p = Plane::zeros(4, 3, 2).unwrap();
    is_invalid(p.fill_from_channel_major(5, &[0.0; 30]), "k > C");
    is_invalid(p.fill_from_channel_major(2, &[0.0; 11]), "short source");
    is_invalid(p.channels_to_channel_major(1, &mut [0.0; 7]), "long out");
    p.fill_from_channel_major(2, &[1.0; 12]).unwrap();
    let q = Plane::zeros(4, 3, 2).unwrap();
    is_invalid(
        p.copy_channels(usize::MAX, &q, 1),
        "channel offset overflow",
    );
    is_invalid(
        p.copy_channels(1, &Plane::zeros(4, 3, 3).unwrap(), 1),
        "dims",
    );
    let conv = Conv2d::new(&conv2d_weights(8, 8), true, Isa::PORTABLE).unwrap();
    let input = Plane::zeros(conv.padded_inputs(), 4, 4).unwrap();
    let mut out = Plane::zeros(conv.padded_channels(), 4, 2).unwrap();
    is_invalid(
        conv.run(
            &input,
            Outputs {
                full: Some(&mut out),
                pooled: None,
            },
        ),
        "2D output of other dims",
    );
}
