//! Where parsed particles go: a [`ParticleSink`] takes them batch by batch, in file order.
//!
//! The parsers work through a file in windows and parse each window on all cores into
//! uninitialised slots the sink hands out ([`ParticleSink::batch`]); once every slot of
//! the batch is written they [`commit`](ParticleSink::commit) it. A `Vec<Particle>` is a
//! sink whose batches are its spare capacity, so a full load still parses straight into
//! the scene's array with no intermediate copy. A bounded sink (the coordinator's
//! streaming validation, `crate::scene_source`) reuses one buffer of at most
//! [`ParticleSink::batch_limit`] particles, so a file of any size is checked in constant
//! memory.

use std::mem::MaybeUninit;

use crate::scene::Particle;

/// A consumer of parsed particles, in file order.
///
/// The protocol: optionally [`reserve`](ParticleSink::reserve) once with the set's total;
/// then repeatedly `batch(n)` (with `n <= batch_limit()`), write all `n` slots, and
/// `commit(n)`. A parser that fails between `batch` and `commit` simply returns its
/// error; the slots are forgotten. Particles already committed stay committed: callers
/// that must leave nothing behind on error (see [`super::load_set_into`]) roll back
/// themselves.
pub trait ParticleSink {
    /// The most particles one batch may hold. Parsers size their windows so that no batch
    /// is larger (for text formats by assuming at least [`MIN_RECORD_BYTES`] bytes per
    /// record line).
    fn batch_limit(&self) -> usize {
        usize::MAX
    }

    /// A hint that `total` more particles follow (binary formats know their count up
    /// front): a `Vec` allocates them at once instead of growing window by window.
    fn reserve(&mut self, _total: usize) {}

    /// `n` uninitialised slots for the next particles, `n <= batch_limit()`.
    fn batch(&mut self, n: usize) -> &mut [MaybeUninit<Particle>];

    /// The `n` slots of the last [`batch`](ParticleSink::batch) are all written: they are
    /// the next `n` particles.
    fn commit(&mut self, n: usize);
}

/// The shortest record line of any text format, newline included (`0,0,0\n`): a window
/// of `b` bytes holds at most `b / MIN_RECORD_BYTES` records.
pub const MIN_RECORD_BYTES: usize = 6;

impl ParticleSink for Vec<Particle> {
    fn reserve(&mut self, total: usize) {
        self.reserve_exact(total);
    }

    fn batch(&mut self, n: usize) -> &mut [MaybeUninit<Particle>] {
        self.reserve_exact(n);
        &mut self.spare_capacity_mut()[..n]
    }

    fn commit(&mut self, n: usize) {
        assert!(n <= self.capacity() - self.len(), "commit past the batch handed out");
        // SAFETY: the caller wrote all `n` slots of the spare capacity handed out by
        // `batch(n)` (the trait's protocol), and `Particle` is `Copy`.
        unsafe { self.set_len(self.len() + n) };
    }
}

/// A sink that keeps one reusable buffer of at most `limit` particles and hands each
/// committed batch to a function: constant memory whatever the file's size.
pub struct BatchSink<F: FnMut(&[Particle])> {
    buf: Vec<Particle>,
    limit: usize,
    each: F,
}

impl<F: FnMut(&[Particle])> BatchSink<F> {
    /// Batches of at most `limit` (at least 1) particles, each passed to `each`.
    pub fn new(limit: usize, each: F) -> BatchSink<F> {
        BatchSink {
            buf: Vec::new(),
            limit: limit.max(1),
            each,
        }
    }

    /// Bytes the buffer holds on to.
    pub fn buffer_bytes(&self) -> usize {
        self.buf.capacity() * std::mem::size_of::<Particle>()
    }
}

impl<F: FnMut(&[Particle])> ParticleSink for BatchSink<F> {
    fn batch_limit(&self) -> usize {
        self.limit
    }

    fn batch(&mut self, n: usize) -> &mut [MaybeUninit<Particle>] {
        assert!(
            n <= self.limit,
            "a batch of {n} particles exceeds the sink's limit of {}",
            self.limit
        );
        self.buf.clear();
        self.buf.reserve_exact(n);
        &mut self.buf.spare_capacity_mut()[..n]
    }

    fn commit(&mut self, n: usize) {
        assert!(n <= self.buf.capacity(), "commit past the batch handed out");
        // SAFETY: as for `Vec`: the caller wrote all `n` slots handed out by `batch(n)`.
        unsafe { self.buf.set_len(n) };
        (self.each)(&self.buf);
        self.buf.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fill(sink: &mut dyn ParticleSink, from: usize, n: usize) {
        for (k, slot) in sink.batch(n).iter_mut().enumerate() {
            slot.write(Particle {
                center: [(from + k) as f64, 0.0, 0.0],
                radius: 1.0,
                color: [1.0; 3],
                opacity: 1.0,
            });
        }
        sink.commit(n);
    }

    #[test]
    fn a_vec_appends_batches_in_order() {
        let mut v: Vec<Particle> = Vec::new();
        ParticleSink::reserve(&mut v, 5);
        fill(&mut v, 0, 2);
        fill(&mut v, 2, 3);
        assert_eq!(
            v.iter().map(|p| p.center[0]).collect::<Vec<_>>(),
            [0.0, 1.0, 2.0, 3.0, 4.0]
        );
    }

    #[test]
    fn a_batch_sink_sees_every_particle_once_in_bounded_memory() {
        let mut seen = Vec::new();
        let mut s = BatchSink::new(3, |b: &[Particle]| seen.extend(b.iter().map(|p| p.center[0])));
        assert_eq!(s.batch_limit(), 3);
        fill(&mut s, 0, 3);
        fill(&mut s, 3, 1);
        assert!(s.buffer_bytes() <= 3 * 64);
        drop(s);
        assert_eq!(seen, [0.0, 1.0, 2.0, 3.0]);
    }
}
