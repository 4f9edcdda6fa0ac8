"""Baselines of the system-identification study: one-step models of the next observation.

Each family is a frozen dataclass (its sizes and training budget) with

    spec.fit_many(datasets, seed=0) -> list[fitted]

where ``datasets`` is a list of ``(obs (N, T, D), act (N, T, U))`` pairs of the same shapes (the
24 splits), fitted in one compiled program where the shapes allow, and every ``fitted`` has

    fitted.forecast(obs, act, horizon) -> (N, T, H, D)   # [n, t, h-1] predicts x_{t+h} from
                                                         # start t, fed the true u_t..u_{t+h-1};
                                                         # NaN where the target is past the end
    fitted.nmse(obs, act, horizons) -> {h: float}        # the protocol's NMSE, as FitResult.nmse
    fitted.num_params -> int

the same forecasting convention as :meth:`hybrid_ppl.FitResult.forecast` with one lag, so every
model of the study is scored on exactly the same targets. The AR-HMM baseline is the rAR-HMM with
stationary transitions (:class:`hybrid_ppl.ARHMM`).
"""
