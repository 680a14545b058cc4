"""observed_order and richardson on sequences whose answer is known exactly, and ConvergenceStudy.extrapolated."""

from __future__ import annotations

import math

import pytest

import popocp
from popocp.analysis.convergence import ConvergenceRow

from .conftest import ROOT


def model_sequence(limit: float, constant: float, order: float, cells: list[int]) -> list[float]:
    """J_M = J* + C·M^(−p): the asymptotic error model that both formulas assume."""
    return [limit + constant * m**-order for m in cells]


def test_powers_of_two_give_the_order_and_the_limit_exactly():
    # J_M = 1 + M^-p with M = 2^k: every value and difference is a binary fraction, so there is no round-off at all
    for order in (1, 2, 3):
        values = model_sequence(1.0, 1.0, order, [2**k for k in range(3, 9)])
        assert popocp.observed_order(values) == [None, None, *[float(order)] * 4]
    # p = 1: 2^p − 1 = 1, so Richardson is exact in binary too
    assert popocp.richardson(model_sequence(1.0, 1.0, 1, [8, 16, 32]), 1.0) == 1.0
    # p = 2: one division by 3 (relative error ≤ 2^-53) of a difference 3·2^-12 away from 1
    assert popocp.richardson(model_sequence(1.0, 1.0, 2, [32, 64]), 2.0) == pytest.approx(1.0, rel=1e-15, abs=0)


@pytest.mark.parametrize("order", [0.5, 1.3, 2.7, 4.6])
@pytest.mark.parametrize("constant", [-3.0, 0.8])
def test_the_error_model_gives_its_order_and_limit_to_round_off(order, constant):
    cells = [50, 100, 200, 400]
    values = model_sequence(1.4, constant, order, cells)
    orders = popocp.observed_order(values)
    assert orders[:2] == [None, None]
    # Round-off only: each J is within ulp = 2.2e-16·1.4 of J_M, so each difference is within 2 ulp (plus
    # 1 ulp for the subtraction), each ratio within 2·3 ulp/|smallest difference| relative, and p within that
    # over ln 2 (the smallest difference is 1.3e-7 for p = 2.7 and 5e-10 for p = 4.6).
    ulp = 2.2e-16 * 1.4
    smallest = abs(values[-1] - values[-2])
    order_error = 6 * ulp / smallest / math.log(2)
    assert orders[2:] == pytest.approx([order, order], abs=order_error)
    # Richardson with the exact order: J* to the round-off of J_2M + ΔJ/(2^p − 1), a few ulp over 2^p − 1
    rounding = 3 * ulp * (1 + 1 / (2**order - 1))
    assert popocp.richardson(values, order) == pytest.approx(1.4, abs=rounding)
    # with the observed order the error in p enters through ∂/∂p [ΔJ/(2^p − 1)] = −ΔJ·ln2·2^p/(2^p − 1)²
    slope = smallest * math.log(2) * 2**order / (2**order - 1) ** 2
    assert popocp.richardson(values, orders[-1]) == pytest.approx(1.4, abs=rounding + slope * order_error)


@pytest.mark.parametrize("ratio", [3, 4])
def test_other_refinement_ratios_give_the_order_and_the_limit(ratio):
    """J_M = 1 + M^-p on M, rM, r²M, …: log base r, and Richardson with r^p − 1."""
    cells = [8 * ratio**k for k in range(4)]
    for order in (1.0, 2.0):
        values = model_sequence(1.0, 1.0, order, cells)
        orders = popocp.observed_order(values, cells)
        assert orders[:2] == [None, None] and orders[2:] == pytest.approx([order, order], rel=1e-9)
        assert popocp.richardson(values, orders[-1], ratio) == pytest.approx(1.0, abs=1e-12)


def test_grids_not_refined_by_one_ratio_have_no_order():
    """The reported defect: 16, 20, 24 cells (ratios 1.25 and 1.2) gave 'order 0.30' from log2 and a Richardson J
    of 0.94 beside computed values of 0.62–0.73."""
    values = model_sequence(1.0, 1.0, 2.0, [16, 20, 24, 30])
    assert popocp.observed_order(values, [16, 20, 24, 30]) == [None, None, None, None]
    on_one_ratio = [*values[:2], 1.0 + 25**-2.0]  # 16, 20, 25: both ratios 1.25
    assert popocp.observed_order(on_one_ratio, [16, 20, 25])[2] == pytest.approx(2.0, rel=1e-9)


@pytest.mark.parametrize(
    ("cells", "schemes", "message"),
    [
        ([], ["upwind1"], "cells: must be positive and strictly increasing (at least one), not []"),
        ([16, 16], ["upwind1"], "cells: must be positive and strictly increasing"),
        ([16, 32.0], ["upwind1"], "cells: the cell counts must be whole numbers, not [16, 32.0]"),
        ("16", ["upwind1"], "cells: the cell counts must be whole numbers"),
        ([16], [], "schemes: give one scheme or more, as a list"),
        ([16], "upwind1", "schemes: give one scheme or more, as a list"),
        ([16], ["upwind9"], "schemes: unknown scheme 'upwind9'"),
        ([16, 32], ["upwind1", "upwind1"], "schemes: scheme 'upwind1' is given twice"),  # IndexError after solving
    ],
)
def test_the_api_refuses_bad_grids_in_one_line_before_solving(cells, schemes, message):
    problem = popocp.load(ROOT / "problems" / "milutinovic_lima_2006.yaml")
    with pytest.raises(popocp.SpecError) as caught:
        popocp.convergence(problem, cells=cells, schemes=schemes)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_the_formulas_refuse_what_has_no_meaning():
    """An IndexError for fewer cell counts than values, a ZeroDivisionError for cells 0 or a ratio of 1."""
    with pytest.raises(ValueError, match=r"cells must be one whole number >= 1 per value \(3\)"):
        popocp.observed_order([1.0, 1.5, 1.7], cells=[10, 20])
    with pytest.raises(ValueError, match="cells must be one whole number >= 1 per value"):
        popocp.observed_order([1.0, 1.5, 1.7], cells=[0, 0, 0])
    for order, ratio in ((0.0, 2.0), (2.0, 1.0), (-1.0, 2.0)):
        with pytest.raises(ValueError, match="Richardson needs a refinement ratio > 1 and an order > 0"):
            popocp.richardson([1.0, 1.5], order, ratio)


def test_equal_values_have_no_order():
    assert popocp.observed_order([1.2, 1.2, 1.2]) == [None, None, None]
    # converged exactly between the last two grids: no finite order either
    assert popocp.observed_order([1.0, 1.1, 1.1]) == [None, None, None]
    # no change between the first two grids, then a change: not converging
    assert popocp.observed_order([1.1, 1.1, 1.2]) == [None, None, None]


def test_a_non_monotone_sequence_has_no_order():
    # the second difference is larger than the first: outside the asymptotic range
    assert popocp.observed_order([1.0, 1.1, 1.3]) == [None, None, None]
    # equal steps (exact in binary): |ΔJ| does not shrink, so there is no positive order
    assert popocp.observed_order([1.0, 1.25, 1.5]) == [None, None, None]
    # an order where the differences shrink (0.5 then 0.125: 4 = 2^2) and None where they grow again
    assert popocp.observed_order([1.0, 1.5, 1.625, 2.125]) == [None, None, 2.0, None]


def test_short_sequences_and_a_missing_order():
    assert popocp.observed_order([]) == []
    assert popocp.observed_order([1.0]) == [None]
    assert popocp.observed_order([1.0, 2.0]) == [None, None]
    assert popocp.richardson([1.0, 1.1], None) is None
    assert popocp.richardson([1.0], 2.0) is None
    assert popocp.richardson([], 2.0) is None


def test_the_readme_upwind3_column():
    """The convergence table of 3577f0a, once in the README (upwind3, re-optimised J, six digits): orders 2.11, 2.69,
    2.92, Richardson 1.400249.

    The printed J are rounded to ±5e-7, so the differences carry ±1e-6; the smallest, 3.15e-4, makes the order
    uncertain by 1e-6/3.15e-4/ln 2 ≈ 0.005, on top of the two printed decimals (±0.005).
    """
    values = [1.315980, 1.382175, 1.397506, 1.399887, 1.400202]
    orders = popocp.observed_order(values)
    assert orders[:2] == [None, None]
    assert orders[2:] == pytest.approx([2.11, 2.69, 2.92], abs=0.01)
    # ±1e-6 in the last difference over 2^p − 1 ≈ 6.6, plus the printed ±5e-7 twice
    assert popocp.richardson(values, orders[-1]) == pytest.approx(1.400249, abs=2e-6)


def row(scheme: str, cells: int, J: float, reference: float, order=None, reference_order=None) -> ConvergenceRow:
    return ConvergenceRow(scheme, cells, J, J, reference, {}, 0, 0.0, "ok", order, reference_order)


def test_study_extrapolates_each_column_with_its_own_last_order():
    re_optimised = model_sequence(1.0, 1.0, 1, [8, 16, 32])  # limit 1, order 1
    reference = model_sequence(2.0, -1.0, 2, [8, 16, 32])  # limit 2, order 2
    orders, reference_orders = popocp.observed_order(re_optimised), popocp.observed_order(reference)
    rows = [
        row("upwind5", m, J, R, p, q)
        for m, J, R, p, q in zip([8, 16, 32], re_optimised, reference, orders, reference_orders)
    ]
    study = popocp.ConvergenceStudy((row("upwind1", 8, 0.5, 0.5), *rows))
    assert study.schemes == ("upwind1", "upwind5")
    assert study.extrapolated("upwind5") == 1.0
    assert study.extrapolated("upwind5", reference=True) == pytest.approx(2.0, rel=1e-15, abs=0)
    assert study.extrapolated("upwind1") is None  # one grid: no order
    assert study.extrapolated("no such scheme") is None
    assert study.summary()["richardson"]["upwind5"] == {
        "reoptimised": 1.0,
        "reference_control": study.extrapolated("upwind5", True),
    }
