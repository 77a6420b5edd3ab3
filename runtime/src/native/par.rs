//! The kernels' data parallelism: rayon's parallel iterators, or, under Miri, the same calls run
//! sequentially on std iterators.
//!
//! Miri cannot finish rayon's registry (crossbeam-epoch stops it under Stacked Borrows, and under
//! Tree Borrows the thread pool alone takes hours), yet the kernels' `unsafe` is what Miri should
//! check. Every kernel imports this module instead of `rayon::prelude`, so the code Miri runs is the
//! code that ships, with the jobs run one after another.

#[cfg(not(miri))]
pub use rayon::prelude::*;

#[cfg(miri)]
pub use sequential::*;

#[cfg(miri)]
mod sequential {
    /// `par_chunks_mut` as `chunks_mut`.
    pub trait ParallelSliceMut<T> {
        fn par_chunks_mut(&mut self, size: usize) -> std::slice::ChunksMut<'_, T>;
    }

    impl<T> ParallelSliceMut<T> for [T] {
        fn par_chunks_mut(&mut self, size: usize) -> std::slice::ChunksMut<'_, T> {
            self.chunks_mut(size)
        }
    }

    /// `into_par_iter` as `into_iter`.
    pub trait IntoParallelIterator: IntoIterator + Sized {
        fn into_par_iter(self) -> Self::IntoIter {
            self.into_iter()
        }
    }

    impl<I: IntoIterator> IntoParallelIterator for I {}

    /// rayon's `for_each_init`: one scratch value for the whole (sequential) run.
    pub trait ForEachInit: Iterator + Sized {
        fn for_each_init<T, I, F>(self, init: I, mut op: F)
        where
            I: Fn() -> T,
            F: FnMut(&mut T, Self::Item),
        {
            let mut state = init();
            self.for_each(|item| op(&mut state, item));
        }
    }

    impl<It: Iterator> ForEachInit for It {}
}
