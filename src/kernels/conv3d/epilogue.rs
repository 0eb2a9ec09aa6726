//! The inference epilogue: a folded BatchNorm, an optional residual and an optional ReLU
//! applied to a convolution's output as it is written.

use rayon::prelude::*;

/// A folded BatchNorm, an optional residual and an optional ReLU applied to a convolution's
/// output as it is written: `act(y * scale[o] + shift[o] + residual)`.
pub(crate) struct Epilogue<'a> {
    /// Per output channel factor.
    pub scale: &'a [f32],
    /// Per output channel offset.
    pub shift: &'a [f32],
    /// Added after the affine map (`[n, co, positions]`, like the output).
    pub residual: Option<&'a [f32]>,
    /// Whether a ReLU follows.
    pub relu: bool,
}

impl Epilogue<'_> {
    /// Maps `row[i] := act(row[i] * scale[o] + shift[o] + residual[at + i])` for output
    /// channel `o`; `at` is the row's offset in the whole output.
    #[inline]
    pub(crate) fn apply_row(&self, o: usize, at: usize, row: &mut [f32]) {
        let (s, t, relu) = (self.scale[o], self.shift[o], self.relu);
        // Not `max`: it would turn a NaN (a broken checkpoint, an overflow) into 0 and give
        // plausible disparities instead of the NaN that shows something went wrong.
        let act = |v: f32| if relu && v < 0.0 { 0.0 } else { v };
        match self.residual {
            Some(r) => {
                let r = &r[at..at + row.len()];
                for (d, &q) in row.iter_mut().zip(r) {
                    *d = act(*d * s + t + q);
                }
            }
            None => row.iter_mut().for_each(|d| *d = act(*d * s + t)),
        }
    }

    /// `act(v * scale[o] + shift[o] + residual[at])` for one value of output channel `o` at
    /// offset `at` of the whole output (the same arithmetic as [`Epilogue::apply_row`]).
    #[inline]
    pub(crate) fn value(&self, o: usize, at: usize, v: f32) -> f32 {
        let mut y = v * self.scale[o] + self.shift[o];
        if let Some(r) = self.residual {
            y += r[at];
        }
        if self.relu && y < 0.0 {
            0.0
        } else {
            y
        }
    }

    /// Applies the epilogue in place to a whole output, `[n, co, p]` with `p` positions per
    /// channel.
    pub(crate) fn apply_in_place(&self, out: &mut [f32], co: usize, p: usize) {
        if p == 0 || co == 0 {
            return;
        }
        out.par_chunks_mut(p)
            .enumerate()
            .for_each(|(row, chunk)| self.apply_row(row % co, row * p, chunk));
    }
}

#[cfg(test)]
mod tests {
    use super::Epilogue;

    #[test]
    fn the_epilogue_maps_rows_and_keeps_nans() {
        let (scale, shift) = ([2.0f32, 0.5], [1.0f32, -1.0]);
        let residual: Vec<f32> = (0..8).map(|i| i as f32).collect();
        let epi = Epilogue {
            scale: &scale,
            shift: &shift,
            residual: Some(&residual),
            relu: true,
        };
        let mut out = [1.0, -3.0, f32::NAN, 0.0, 4.0, -8.0, f32::NAN, 2.0];
        epi.apply_in_place(&mut out, 2, 2);
        // Channel 0: 2v + 1 + r; channel 1: v / 2 - 1 + r; batch item 2 repeats them.
        assert_eq!(&out[..2], &[3.0, 0.0]);
        assert!(out[2].is_nan(), "{out:?}");
        assert_eq!(&out[3..6], &[2.0, 13.0, 0.0]);
        assert!(out[6].is_nan(), "{out:?}");
        assert_eq!(out[7], 7.0);
    }
}
