"""``cvfl bench peers``: one FedAvg workload in plain PyTorch, cvfl simulate, cvfl launch and Flower's two engines.

:mod:`.workload` writes the workload from cvfl's own run; :mod:`.plain` is the computation every row
shares (numpy and torch only: Flower's rows load it by path in their own virtualenv, :mod:`.flower_env`);
:mod:`.algorithm` is the plug-in cvfl's rows run; :mod:`.rows` and :mod:`.procs` run and measure each
row; :mod:`.harness` judges the curves and takes the ratios; :mod:`.report` the table and the figure.
``flower_app/`` is Flower's side (a ServerApp and a ClientApp, and the two engines' entry points).
"""
