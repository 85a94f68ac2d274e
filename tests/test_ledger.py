"""The iSAM2 factor ledger against a plain list model: indices, live counts and compaction."""

import numpy as np
from vislam.smoothers.ledger import FactorLedger


def test_ledger_matches_a_list_model_through_adds_removes_and_compactions():
    rng = np.random.default_rng(0)
    ledger, model = FactorLedger(), []  # model: [factor or None, landmark]
    for step in range(600):
        action = rng.choice(["add", "remove", "remove_landmark", "compact"], p=[0.6, 0.25, 0.1, 0.05])
        if action == "add":
            lid = int(rng.integers(0, 20)) if rng.random() < 0.8 else None
            factor = object()
            ledger.add(factor, lid)
            model.append([factor, lid])
        elif action == "remove" and model:
            i = int(rng.integers(0, len(model)))
            assert ledger.remove(i) == (model[i][0] is not None)
            model[i][0] = None
        elif action == "remove_landmark":
            lid = int(rng.integers(0, 20))
            live = sum(1 for f, m in model if m == lid and f is not None)
            assert ledger.remove_landmark(lid) == live
            for entry in model:
                if entry[1] == lid:
                    entry[0] = None
        elif action == "compact":
            i = int(rng.integers(0, len(model))) if model else 0
            if model and model[i][0] is not None:
                expected = sum(1 for f, _ in model[:i] if f is not None)
                assert ledger.compacted_index(i) == expected
            ledger.compact()
            model = [entry for entry in model if entry[0] is not None]
        assert len(ledger) == sum(1 for f, _ in model if f is not None)
        assert ledger.next_index == len(model)
        assert ledger.live() == [i for i, (f, _) in enumerate(model) if f is not None]
    for lid in range(20):
        assert ledger.of_landmark(lid) == [i for i, (f, m) in enumerate(model) if m == lid and f is not None]
