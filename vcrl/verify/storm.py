"""Model-check an `InducedDTMC` with Storm (stormpy, an optional test dependency).

Storm solves P=? [F "goal"] on the explicit chain with its own graph
precomputations and a sound iterative method, independently of the
exit-distribution route of `vcrl.verify.composite`; agreement to 1e-9 is the
cross-check issue 3 asks for.
"""

from __future__ import annotations

import numpy as np

from vcrl.verify.dtmc import InducedDTMC


def to_stormpy(dtmc: InducedDTMC):
    """The chain as a `stormpy` sparse DTMC with labels "init", "goal" and "fail"."""
    from stormpy import datastructures, models

    m = dtmc.matrix.tocsr()
    m.sort_indices()  # the builder takes entries row by row, columns ascending
    n = dtmc.n_states
    builder = datastructures.SparseMatrixBuilder[float](rows=n, columns=n, entries=m.nnz)
    rows = np.repeat(np.arange(n), np.diff(m.indptr))
    builder.add_next_values(rows.tolist(), m.indices.tolist(), m.data.tolist())
    labeling = models.StateLabeling(n)
    for label, state in (("init", dtmc.initial), ("goal", dtmc.goal), ("fail", dtmc.fail)):
        labeling.add_label(label)
        labeling.add_label_to_state(label, int(state))
    components = models.SparseModelComponents[float](transition_matrix=builder.build(), state_labeling=labeling)
    return models.SparseDtmc[float](components)


def storm_reach_probability(dtmc: InducedDTMC, precision: float = 1e-12) -> float:
    """P(<> goal) from the initial node, computed by Storm with a sound method to `precision`."""
    import stormpy
    from stormpy import environments

    model = to_stormpy(dtmc)
    env = environments.sound()
    native = env.solver().native()
    native.precision = stormpy.Rational(precision)
    native.relative_termination_criterion = False
    prop = stormpy.parse_properties('P=? [F "goal"]')[0]
    result = stormpy.model_checking(model, prop, only_initial_states=True, environment=env)
    return float(result.get_value(dtmc.initial))
