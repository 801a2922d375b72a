//! Per-thread scratch buffers, reused across calls: fresh pages cost a
//! zeroing pass and page faults (~21% of the network time when every
//! operand panel was a new allocation).

use std::cell::RefCell;

thread_local! {
    /// Per-thread scratch buffers, reused across calls (see the module docs):
    /// a stack per slot, one buffer per level of nesting.
    static SCRATCH: [RefCell<Vec<Vec<f32>>>; 4] = const {
        [const { RefCell::new(Vec::new()) }; 4]
    };
}

/// The scratch slot of small per-call buffers (a Winograd transform's rows
/// of one channel), apart from the large operands of slots 0-2 so that a
/// transform running inside them does not take theirs.
pub(crate) const SMALL: usize = 3;

/// Most buffers kept per slot and thread (levels of re-entrant nesting).
const SCRATCH_DEPTH: usize = 4;

/// Runs `f` on `len` elements of scratch buffer `slot` (stale contents):
/// [`Scratch::take`] for a closure.
#[inline]
pub(crate) fn with_scratch<R>(slot: usize, len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    f(&mut Scratch::take(slot, len))
}

/// `len` elements of a per-thread scratch buffer (stale contents), given
/// back to its slot on drop.
///
/// The buffer is popped off its slot's stack while it is held, so a
/// re-entrant call on the same thread (rayon work stealing, as when the
/// head's two towers run side by side) takes the next buffer instead of a
/// `RefCell` panic, and finds it there again next time: a fresh 10 MB buffer
/// per nested call cost its zeroing and page faults (~3 ms each). Unlike
/// [`with_scratch`], it needs no closure: a closure written in an
/// `#[inline(always)]` function that gets AVX2 only by being inlined into a
/// `#[target_feature]` one (the portable Winograd transforms) is compiled
/// without it.
pub(crate) struct Scratch {
    slot: usize,
    len: usize,
    buf: Vec<f32>,
}

impl Scratch {
    /// The next buffer of `slot`'s stack (a new one if it is empty), grown
    /// to at least `len` elements.
    #[inline]
    pub(crate) fn take(slot: usize, len: usize) -> Self {
        let mut buf = SCRATCH
            .with(|s| s[slot].borrow_mut().pop())
            .unwrap_or_default();
        if buf.len() < len {
            buf.resize(len, 0.0);
        }
        Self { slot, len, buf }
    }
}

impl std::ops::Deref for Scratch {
    type Target = [f32];
    #[inline]
    fn deref(&self) -> &[f32] {
        &self.buf[..self.len]
    }
}

impl std::ops::DerefMut for Scratch {
    #[inline]
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[..self.len]
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        // (`try_with`: a buffer dropped while the thread exits is freed.)
        let _ = SCRATCH.try_with(|s| {
            let mut stack = s[self.slot].borrow_mut();
            if stack.len() < SCRATCH_DEPTH {
                stack.push(buf);
            }
        });
    }
}
