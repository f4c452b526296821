//! How evenly a PnP pose's inliers cover the image: the fraction of the cells of a coarse grid
//! over frame `k` that hold at least one inlier pixel.
//!
//! Why: an inlier count says how many correspondences agree, not where they are. A pose fitted to
//! inliers bunched in one corner (a textured facade, the road just ahead) constrains the
//! translation along the viewing direction poorly, which is where step-length errors come from;
//! the coverage shows it in the per-frame diagnostics without changing any decision.

use nalgebra::Vector2;

/// Columns and rows of the coverage grid (8x6: cells about as wide as tall on 4:3 to 16:9
/// images, coarse enough that a well-spread set of 30 inliers can fill most of them).
pub const COVERAGE_GRID: (usize, usize) = (8, 6);

/// Fraction in `[0, 1]` of the `cols x rows` cells of a `width x height` image holding at least
/// one of the `pixels` marked in `inliers` (pixel centres at integer coordinates, so the image
/// spans `[-0.5, width - 0.5]`). Pixels outside the image or not finite count in no cell; a
/// zero-sized image or grid covers nothing (0). `inliers` shorter than `pixels` marks only the
/// first pixels.
pub fn inlier_coverage(
    pixels: &[Vector2<f64>],
    inliers: &[bool],
    width: u32,
    height: u32,
    (cols, rows): (usize, usize),
) -> f64 {
    if width == 0 || height == 0 || cols == 0 || rows == 0 {
        return 0.0;
    }
    let (w, h) = (f64::from(width), f64::from(height));
    let mut hit = vec![false; cols * rows];
    for (p, _) in pixels.iter().zip(inliers).filter(|&(_, &inlier)| inlier) {
        let (x, y) = (p.x + 0.5, p.y + 0.5);
        if !(x >= 0.0 && y >= 0.0 && x <= w && y <= h) {
            continue;
        }
        let cx = ((x / w * cols as f64) as usize).min(cols - 1);
        let cy = ((y / h * rows as f64) as usize).min(rows - 1);
        hit[cy * cols + cx] = true;
    }
    hit.iter().filter(|&&h| h).count() as f64 / (cols * rows) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inliers_in_three_cells_cover_three_of_forty_eight() {
        // 160x96 on the 8x6 grid: cells of 20x16 pixels.
        let px = |u: f64, v: f64| Vector2::new(u, v);
        let pixels = [
            px(0.0, 0.0),      // cell (0, 0)
            px(10.0, 8.0),     // cell (0, 0) again
            px(159.0, 95.0),   // cell (7, 5), the last
            px(45.0, 40.0),    // cell (2, 2)
            px(100.0, 50.0),   // an outlier: not counted
            px(-3.0, 10.0),    // outside the image: not counted
            px(f64::NAN, 1.0), // not finite: not counted
        ];
        let inliers = [true, true, true, true, false, true, true];
        let c = inlier_coverage(&pixels, &inliers, 160, 96, COVERAGE_GRID);
        assert_eq!(c, 3.0 / 48.0);
        assert_eq!(
            inlier_coverage(&pixels, &[false; 7], 160, 96, COVERAGE_GRID),
            0.0
        );
        assert_eq!(
            inlier_coverage(&pixels, &inliers, 0, 96, COVERAGE_GRID),
            0.0
        );
        // One inlier in every cell: full coverage.
        let all: Vec<Vector2<f64>> = (0..48)
            .map(|i| px(20.0 * (i % 8) as f64 + 9.5, 16.0 * (i / 8) as f64 + 7.5))
            .collect();
        assert_eq!(
            inlier_coverage(&all, &[true; 48], 160, 96, COVERAGE_GRID),
            1.0
        );
    }
}
