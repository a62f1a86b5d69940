"""Model-free NSG against model-free Kakade NPG (NTD) on random MDPs (ch. 5.5 setting).

python trainers/model_free_nsg.py                      # α sweep, then PNG + CSVs + JSON in Hydra's
                                                       # run directory (a rerun there resumes)
python trainers/model_free_nsg.py 'n_states=[10]' 'algorithms=[nsg,nsg_active_set,kakade_ntd]'
python trainers/model_free_nsg.py alpha_sweep=false 'alphas={nsg: 0.3, kakade_ntd: 1.0}' \
    'algorithms=[nsg,kakade_ntd]'                      # fixed α, no sweep
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.model_free_nsg import ModelFreeNSGConfig, run

main = figure_main(
    "model_free_nsg",
    ModelFreeNSGConfig,
    run,
    "model_free_nsg.png, model_free_nsg.csv, alpha_sweep.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
