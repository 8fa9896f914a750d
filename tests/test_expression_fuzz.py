"""Fuzz the expression compiler with a few hundred seeded hostile expressions (grammar in expression_grammar.py).

``benchmarks/fuzz_expressions.py`` runs the same grammar for 10^4 expressions.
"""

import collections

from expression_grammar import OUTCOMES, check_expression, hostile_expressions

COUNT = 300
SEED = 20240611


def test_hostile_expressions_give_input_error_or_a_clean_evaluation():
    counts = collections.Counter()
    failures = []
    for text in hostile_expressions(COUNT, SEED):
        for dim, outcome in check_expression(text).items():
            counts[outcome] += 1
            if outcome not in OUTCOMES:
                failures.append(f"{dim}-D {text[:80]!r}: {outcome}")
    assert not failures, "\n".join(failures[:20])
    # the grammar must exercise both sides of the contract
    assert counts["accepted"] >= 0.15 * 2 * COUNT, counts
    assert counts["refused"] >= 0.3 * 2 * COUNT, counts


def test_the_grammar_is_reproducible_and_varied():
    first = hostile_expressions(50, SEED)
    assert first == hostile_expressions(50, SEED)
    assert first != hostile_expressions(50, SEED + 1)
    assert len(set(first)) > 40
