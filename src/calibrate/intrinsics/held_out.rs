//! The held-out reprojection over views: the views are dealt into k folds (view i into fold
//! i mod k), each fold is left out in turn, the intrinsics fitted to the other views (from the
//! full estimate), then only the left-out views' poses fitted with those intrinsics fixed; the
//! rms of their corners is what a new view of the same camera would show. Pure.

use super::adjust::{self, Adjustment, State};
use super::{IntrinsicsOptions, View, MIN_VIEWS};

/// One fold's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Fold {
    /// Indices of the views left out.
    pub views: Vec<usize>,
    pub corners: usize,
    pub rms_px: f64,
}

/// The folds and the rms over every held-out corner.
#[derive(Debug, Clone, PartialEq)]
pub struct HeldOutViews {
    pub folds: Vec<Fold>,
    pub rms_px: f64,
    pub corners: usize,
}

/// The check, `None` when skipped (`folds` 0) or when a fold would leave fewer than
/// [`MIN_VIEWS`] views to fit.
pub fn held_out(views: &[View], full: &State, options: &IntrinsicsOptions) -> Option<HeldOutViews> {
    let k = options.folds.min(views.len());
    if k < 2 || views.len() - views.len().div_ceil(k) < MIN_VIEWS {
        return None;
    }
    let mut folds = Vec::with_capacity(k);
    let (mut ss_all, mut n_all) = (0.0, 0usize);
    for f in 0..k {
        let (out, kept): (Vec<usize>, Vec<usize>) = (0..views.len()).partition(|i| i % k == f);
        let train: Vec<View> = kept.iter().map(|&i| views[i].clone()).collect();
        let test: Vec<View> = out.iter().map(|&i| views[i].clone()).collect();
        let problem = Adjustment::new(&train, options.model, false, options.loss);
        let start = State {
            parameters: full.parameters.clone(),
            camera_from_board: kept.iter().map(|&i| full.camera_from_board[i]).collect(),
        };
        let trained = adjust::adjust(&problem, start, &options.lm).ok()?;
        // The left-out views' poses alone, with the fold's intrinsics: the full fit's poses are
        // only the start; the optimum does not depend on it.
        let poses_only = Adjustment::new(&test, options.model, true, options.loss);
        let start = State {
            parameters: trained.state.parameters.clone(),
            camera_from_board: out.iter().map(|&i| full.camera_from_board[i]).collect(),
        };
        let fitted = adjust::adjust(&poses_only, start, &options.lm).ok()?;
        let residuals = poses_only.residuals_px(&fitted.state).ok()?;
        let (mut ss, mut n) = (0.0, 0usize);
        for e in residuals.iter().flatten() {
            ss += e[0] * e[0] + e[1] * e[1];
            n += 1;
        }
        ss_all += ss;
        n_all += n;
        folds.push(Fold {
            views: out,
            corners: n,
            rms_px: (ss / n.max(1) as f64).sqrt(),
        });
    }
    Some(HeldOutViews {
        folds,
        rms_px: (ss_all / n_all.max(1) as f64).sqrt(),
        corners: n_all,
    })
}
