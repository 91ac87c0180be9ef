"""Issue 21 item 3: a run folder's figures are cheaper to save and the same pictures. The
fixed title position is where matplotlib's automatic placement puts it (pixel for pixel),
and the saved PNGs are what the figures render."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

import ilctrack
from ilctrack.config.load import validate
from ilctrack.paper.configs import paper_config
from ilctrack.plots import runs
from tests.conftest import make_config


def pixels(fig, dpi: int = runs.RUN_DPI) -> np.ndarray:
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()


def automatic_title_pixels(draw) -> np.ndarray:
    """The figure with the fixed margins but matplotlib's automatic title placement."""
    fig = draw()
    runs.fixed_margins(fig)
    for ax in fig.axes:
        if ax.get_title():
            ax._autotitlepos = True  # undo set_title(y=1.0): matplotlib's own placement
            ax.title.set_y(1.0)
    return pixels(fig)


@pytest.fixture(scope="module")
def results():
    mine = make_config(
        "ilc_qp", "duration=6.0", "collocation.waypoints.1.position=[-1.5, 0.4]", name="mine"
    )
    data = paper_config("ilc_mf")
    data["collocation"]["solver"] = "direct"
    data["controller"]["max_iterations"] = 8  # extra experiments: a second x axis on top
    return {"ilc_qp": ilctrack.run(mine), "ilc_mf": ilctrack.run(validate(data, "test"))}


@pytest.mark.parametrize("name", ["path", "error", "inputs"])
@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_mf"])
def test_the_fixed_title_is_where_matplotlib_puts_it(results, kind, name):
    result = results[kind]
    draw = {
        "path": lambda: runs.plot_path(result),
        "error": lambda: runs.plot_error_history(result),
        "inputs": lambda: runs.plot_inputs(result),
    }[name]
    fig = draw()
    runs.fixed_margins(fig)
    fixed = pixels(fig)
    assert np.array_equal(fixed, automatic_title_pixels(draw))
    if kind == "ilc_mf" and name == "error":  # a second axis on top: still automatic
        assert fig.axes[0].child_axes and fig.axes[0]._autotitlepos in (None, True)


def test_saved_run_figures_are_the_rendered_figures(results, tmp_path):
    from PIL import Image

    paths = runs.save_run_figures(results["ilc_qp"], tmp_path)
    figures = runs.plot_run(results["ilc_qp"])
    for path, name in zip(paths, runs.RUN_FIGURE_FILES, strict=True):
        fig = figures[name]
        runs.fixed_margins(fig)
        fig.set_dpi(runs.RUN_DPI)
        expected = pixels(fig)
        with Image.open(path) as image:
            saved = np.asarray(image.convert("RGBA"))
        assert saved.shape == expected.shape  # 100 dpi: 700 x 350 for the inputs
        assert np.array_equal(saved, expected)
