//! The report's plots as SVG text, drawn with plotters' SVG backend. Text becomes SVG `<text>`
//! elements (plotters' font-less layout estimate), so no font files are needed on the box.
//! Pure: returns strings; the caller writes them.

use plotters::prelude::*;

/// Width and height of every plot, px.
const SIZE_PX: (u32, u32) = (560, 420);

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// A range around `values` with 8 % padding, never empty.
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

/// Measured (circles) against model (crosses, joined in pose order) tool positions in one
/// plane, equal scale on both axes so the path keeps its shape.
pub fn path_view(
    title: &str,
    axes: (&str, &str),
    measured: &[(f64, f64)],
    model: &[(f64, f64)],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE_PX).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (x0, x1) = range(measured.iter().chain(model).map(|p| p.0));
        let (y0, y1) = range(measured.iter().chain(model).map(|p| p.1));
        let half = (x1 - x0).max(y1 - y0) / 2.0;
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        // Equal mm per px on both axes (the plot area is about 1.45 times wider than high),
        // with room above the path for the legend.
        let y_span = 2.6 * half;
        let x_span = 1.45 * y_span;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(
                cx - x_span / 2.0..cx + x_span / 2.0,
                cy - half..cy - half + y_span,
            )
            .map_err(err)?;
        chart
            .configure_mesh()
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .x_desc(format!("{} (mm)", axes.0))
            .y_desc(format!("{} (mm)", axes.1))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(model.iter().copied(), RED.mix(0.4)))
            .map_err(err)?;
        chart
            .draw_series(model.iter().map(|&p| Cross::new(p, 4, RED.stroke_width(2))))
            .map_err(err)?
            .label("model b_from_0 * 0_from_6(q) * 6_from_e")
            .legend(|p| Cross::new(p, 4, RED.stroke_width(2)));
        chart
            .draw_series(
                measured
                    .iter()
                    .map(|&p| Circle::new(p, 4, BLUE.stroke_width(1))),
            )
            .map_err(err)?
            .label("measured b_from_e")
            .legend(|p| Circle::new(p, 4, BLUE.stroke_width(1)));
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The legend of a chart's labelled series, at `position`, on a light box.
fn draw_legend<'a, DB, CT>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Result<(), String>
where
    DB: DrawingBackend + 'a,
    CT: CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(position)
        .label_font(("sans-serif", 13))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// Values per image (x = image index), one line per series, with a y label.
pub fn per_image(
    title: &str,
    y_label: &str,
    series: &[(&str, RGBColor, Vec<f64>)],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE_PX).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let n = series.iter().map(|s| s.2.len()).max().unwrap_or(0).max(1);
        let (_, y1) = range(series.iter().flat_map(|s| s.2.iter().copied()).chain([0.0]));
        // Headroom for the legend.
        let y1 = y1 * 1.3;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, 0.0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .x_desc("image (in the order used)")
            .y_desc(y_label)
            .draw()
            .map_err(err)?;
        for (name, colour, values) in series {
            let colour = *colour;
            chart
                .draw_series(
                    LineSeries::new(
                        values.iter().enumerate().map(|(i, v)| (i as f64, *v)),
                        colour,
                    )
                    .point_size(3),
                )
                .map_err(err)?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Quartiles by linear interpolation of sorted values.
fn quantile(sorted: &[f64], p: f64) -> f64 {
    let x = p * (sorted.len() - 1) as f64;
    let (i, f) = (x.floor() as usize, x.fract());
    if i + 1 < sorted.len() {
        sorted[i] * (1.0 - f) + sorted[i + 1] * f
    } else {
        sorted[i]
    }
}

/// Box plots (quartile box, median line, whiskers to the last value within 1.5 IQR, outliers as
/// dots), one per named group; drawn by hand from rectangles and lines.
pub fn box_plots(
    title: &str,
    y_label: &str,
    groups: &[(&str, Vec<f64>)],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE_PX).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (y0, y1) = range(groups.iter().flat_map(|g| g.1.iter().copied()).chain([0.0]));
        let names: Vec<String> = groups.iter().map(|g| g.0.to_string()).collect();
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(-0.5..groups.len() as f64 - 0.5, y0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .x_labels(groups.len())
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_label)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                [(-0.5, 0.0), (groups.len() as f64 - 0.5, 0.0)],
                BLACK.mix(0.3),
            ))
            .map_err(err)?;
        for (g, (_, values)) in groups.iter().enumerate() {
            let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
            if v.is_empty() {
                continue;
            }
            v.sort_by(f64::total_cmp);
            let (q1, q2, q3) = (quantile(&v, 0.25), quantile(&v, 0.5), quantile(&v, 0.75));
            let iqr = q3 - q1;
            let lo = v
                .iter()
                .copied()
                .find(|&x| x >= q1 - 1.5 * iqr)
                .unwrap_or(q1);
            let hi = v
                .iter()
                .rev()
                .copied()
                .find(|&x| x <= q3 + 1.5 * iqr)
                .unwrap_or(q3);
            let x = g as f64;
            let colour = Palette99::pick(g).to_rgba();
            chart
                .draw_series([Rectangle::new(
                    [(x - 0.25, q1), (x + 0.25, q3)],
                    colour.mix(0.3).filled(),
                )])
                .map_err(err)?;
            chart
                .draw_series([Rectangle::new(
                    [(x - 0.25, q1), (x + 0.25, q3)],
                    colour.stroke_width(1),
                )])
                .map_err(err)?;
            chart
                .draw_series([PathElement::new(
                    vec![(x - 0.25, q2), (x + 0.25, q2)],
                    BLACK.stroke_width(2),
                )])
                .map_err(err)?;
            for (a, b) in [(q3, hi), (q1, lo)] {
                chart
                    .draw_series([PathElement::new(vec![(x, a), (x, b)], BLACK)])
                    .map_err(err)?;
                chart
                    .draw_series([PathElement::new(vec![(x - 0.1, b), (x + 0.1, b)], BLACK)])
                    .map_err(err)?;
            }
            chart
                .draw_series(
                    v.iter()
                        .filter(|&&y| y < lo || y > hi)
                        .map(|&y| Circle::new((x, y), 3, BLACK.filled())),
                )
                .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(svg)
}
