//! Progress of the long-running solvers, for a display (`grainforce solve` draws it on a
//! terminal): the ADMM over grains can run for minutes at 10⁵ grains.
//!
//! The hook is per thread ([`with_progress`]): the solvers report from the thread that called
//! them (their parallel loops are inside each step), so a hook set around one `solve` sees only
//! that solve, and the increments of a campaign, solved on rayon's workers, report to nobody.

use std::cell::RefCell;

/// One report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SolveProgress {
    /// The ADMM over grains ([`super::consensus`]), after a round of steps.
    Admm {
        /// Steps done.
        iterations: usize,
        /// The limit.
        max_iterations: usize,
        /// Primal residual over its tolerance (≤ 1 once met).
        primal: f64,
        /// Dual residual over its tolerance (≤ 1 once met).
        dual: f64,
    },
    /// The exact balance after it ([`super::polish::balance`]), every few CGLS steps.
    Balance {
        /// Correction round (from 1).
        round: usize,
        /// CGLS steps of this round.
        steps: usize,
        /// The largest reachable imbalance over the round's stop (≤ 1 once met).
        imbalance: f64,
    },
}

type Hook = Box<dyn Fn(&SolveProgress)>;

thread_local! {
    static HOOK: RefCell<Option<Hook>> = const { RefCell::new(None) };
}

/// Runs `f` with `hook` receiving the progress reports of the solves it makes on this thread;
/// the previous hook (if any) is restored afterwards, also when `f` panics.
pub fn with_progress<R>(hook: impl Fn(&SolveProgress) + 'static, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Hook>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let prev = self.0.take();
            HOOK.with(|h| *h.borrow_mut() = prev);
        }
    }
    let prev = HOOK.with(|h| h.borrow_mut().replace(Box::new(hook)));
    let _restore = Restore(prev);
    f()
}

/// Sends `p` to this thread's hook, if there is one. (A hook that itself reports is ignored
/// rather than re-entered.)
pub(crate) fn report(p: SolveProgress) {
    HOOK.with(|h| {
        if let Ok(h) = h.try_borrow() {
            if let Some(hook) = h.as_ref() {
                hook(&p);
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use std::rc::Rc;

    #[test]
    fn reports_reach_the_hook_of_this_thread_only_while_it_is_set() {
        let seen = Rc::new(Cell::new(0usize));
        let s = seen.clone();
        let p = SolveProgress::Admm { iterations: 20, max_iterations: 100, primal: 3.0, dual: 2.0 };
        report(p); // no hook: nothing happens
        let r = with_progress(
            move |q| {
                assert_eq!(*q, p);
                s.set(s.get() + 1);
            },
            || {
                report(p);
                report(p);
                // Another thread has no hook.
                std::thread::spawn(move || report(p)).join().expect("thread");
                7
            },
        );
        assert_eq!((r, seen.get()), (7, 2));
        report(p);
        assert_eq!(seen.get(), 2, "the hook is gone after with_progress");
    }

    #[test]
    fn the_previous_hook_is_restored_after_a_nested_one_and_after_a_panic() {
        let outer = Rc::new(Cell::new(0usize));
        let o = outer.clone();
        let p = SolveProgress::Balance { round: 1, steps: 10, imbalance: 5.0 };
        with_progress(
            move |_| o.set(o.get() + 1),
            || {
                with_progress(|_| {}, || report(p));
                report(p);
                let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| with_progress(|_| {}, || panic!("inside"))));
                assert!(caught.is_err());
                report(p);
            },
        );
        assert_eq!(outer.get(), 2);
    }
}
