//! How the kernels share out rows: even runs for the register blocks, the two-way row split of
//! the element-wise steps, running on rayon's pool, and faer's parallelism from a thread count.

use faer::Par;

/// `n` items in `n.div_ceil(max)` runs of at most `max`, split evenly (the first `n % runs` get
/// one more): (first, len) of each. How the kernels cut rows into the groups their registers
/// hold (98 rows at 14: 7 × 14; 14 at 6: 5, 5, 4).
pub(crate) fn even_runs(n: usize, max: usize) -> impl Iterator<Item = (usize, usize)> {
    let runs = n.div_ceil(max);
    (0..runs).scan(0, move |first, i| {
        let len = n / runs + usize::from(i < n % runs);
        let at = *first;
        *first += len;
        Some((at, len))
    })
}

/// `f(first_row, rows)` over the two halves of `x`'s rows (`width` values a row), both at once
/// when `parallel`: for the element-wise steps between the products. A rayon worker idle for
/// about 50 us goes to sleep, and waking it costs about 80 us on these VMs (measured), so a
/// serial stretch between two parallel products costs more than the stretch itself.
pub fn split_rows<F>(x: &mut [f32], width: usize, parallel: bool, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync,
{
    split_rows_pair((x, width), (&mut [], 0), parallel, |r0, x, _| f(r0, x));
}

/// [`split_rows`] over two matrices of the same row count at once (`x` rows of `x_width`, `y`
/// rows of `y_width`): `f(first_row, x rows, y rows)`.
pub fn split_rows_pair<F>(
    (x, x_width): (&mut [f32], usize),
    (y, y_width): (&mut [f32], usize),
    parallel: bool,
    f: F,
) where
    F: Fn(usize, &mut [f32], &mut [f32]) + Sync,
{
    let rows = x.len() / x_width.max(1);
    if !parallel || rows < 2 {
        f(0, x, y);
        return;
    }
    let half = rows.div_ceil(2);
    let (xa, xb) = x.split_at_mut(half * x_width);
    let (ya, yb) = y.split_at_mut(half * y_width);
    rayon::join(|| f(0, xa, ya), || f(half, xb, yb));
}

/// Runs `f` on a thread of rayon's pool (the calling thread itself when it is one of them), so
/// that every parallel split inside it is a fork on a worker, not an injection from outside.
///
/// Why: a `rayon::join` from a thread outside the pool queues both halves for the workers and
/// puts the caller to sleep until they are done: 16-20 µs a split on this VM, against 0.5-1 µs
/// for a split made on a worker (measured side by side); a denoising step makes a dozen splits.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

/// The threads of `par`.
pub fn threads(par: Par) -> usize {
    match par {
        Par::Seq => 1,
        Par::Rayon(n) => n.get(),
    }
}

/// Whether `par` has more than one thread.
pub fn is_parallel(par: Par) -> bool {
    threads(par) > 1
}

/// The faer parallelism for `threads` threads (`Par::Seq` for one).
pub fn par(threads: usize) -> Par {
    if threads <= 1 {
        Par::Seq
    } else {
        Par::rayon(threads)
    }
}

#[cfg(test)]
mod tests {
    /// `on_pool` runs its closure on a worker of the pool, from outside it and from inside it.
    #[test]
    fn on_pool_runs_on_a_worker() {
        assert_eq!(rayon::current_thread_index(), None);
        let outer = super::on_pool(|| {
            let inner = super::on_pool(rayon::current_thread_index);
            (rayon::current_thread_index(), inner)
        });
        assert!(outer.0.is_some(), "{outer:?}");
        assert_eq!(outer.0, outer.1, "a nested call stays on the same worker");
    }

    /// Every row is visited once, with its own index, whether split or not.
    #[test]
    fn split_rows_visits_every_row_once_with_its_index() {
        for rows in [0usize, 1, 2, 5] {
            for parallel in [false, true] {
                let mut x = vec![0.0f32; rows * 3];
                super::split_rows(&mut x, 3, parallel, |r0, part| {
                    for (i, row) in part.chunks_exact_mut(3).enumerate() {
                        row.iter_mut().for_each(|v| *v += (r0 + i) as f32 + 1.0);
                    }
                });
                let want: Vec<f32> = (0..rows).flat_map(|r| [r as f32 + 1.0; 3]).collect();
                assert_eq!(x, want, "{rows} rows, parallel {parallel}");
                let (mut a, mut b) = (vec![0.0f32; rows * 2], vec![0.0f32; rows * 4]);
                super::split_rows_pair((&mut a, 2), (&mut b, 4), parallel, |r0, pa, pb| {
                    assert_eq!(pa.len() / 2, pb.len() / 4);
                    for (i, row) in pa.chunks_exact_mut(2).enumerate() {
                        row.fill((r0 + i) as f32 + 1.0);
                    }
                    for (i, row) in pb.chunks_exact_mut(4).enumerate() {
                        row.fill((r0 + i) as f32);
                    }
                });
                // Every row of both, each written once at its own index (none left at zero).
                let want_a: Vec<f32> = (0..rows).flat_map(|r| [r as f32 + 1.0; 2]).collect();
                let want_b: Vec<f32> = (0..rows).flat_map(|r| [r as f32; 4]).collect();
                assert_eq!(a, want_a, "{rows} rows, parallel {parallel}");
                assert_eq!(b, want_b);
            }
        }
    }

    /// The runs cover 0..n in order, each at most `max` long, their lengths one apart at most.
    #[test]
    fn even_runs_split_evenly_and_cover_every_item() {
        assert_eq!(
            super::even_runs(14, 6).collect::<Vec<_>>(),
            [(0, 5), (5, 5), (10, 4)]
        );
        assert_eq!(super::even_runs(98, 14).count(), 7);
        assert_eq!(super::even_runs(0, 4).count(), 0);
        for n in 0..60 {
            for max in 1..20 {
                let runs: Vec<_> = super::even_runs(n, max).collect();
                let mut next = 0;
                for &(at, len) in &runs {
                    assert_eq!(at, next, "{n} in runs of {max}: {runs:?}");
                    assert!((1..=max).contains(&len), "{n} in runs of {max}: {runs:?}");
                    next += len;
                }
                assert_eq!(next, n);
                let lens = runs.iter().map(|r| r.1);
                let (lo, hi) = (lens.clone().min(), lens.max());
                assert!(hi.zip(lo).is_none_or(|(h, l)| h - l <= 1), "{runs:?}");
                assert_eq!(runs.len(), n.div_ceil(max));
            }
        }
    }
}
