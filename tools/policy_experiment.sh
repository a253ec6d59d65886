#!/usr/bin/env bash
# The shipped ViT-LSTM policy, end to end: dataset, training, export, the paper's tables in simulation.
# Each step resumes where it stopped (collect skips finished trial files, train --resume continues).
#   bash tools/policy_experiment.sh [collect|collect-recovery|collect-first|train|ablations|export|tables|all]   (default: all)
#   bash tools/policy_experiment.sh longer|closed-loop|collect-more|collect-causal|causal|collect-dagger|dagger
#   (the comparisons of
#   docs/results/policy.md; not in all)
# Seeds: training scenes from 2000, validation scenes 1000-1015 (the training configs' eval_scenes),
# reported tables from seed 5000 (no tuning or training saw them). WORKERS=2 by default.
set -euo pipefail
step=${1:-all}
W=${WORKERS:-2}
REPORT_SEED=${REPORT_SEED:-5000}
CONFIG=${CONFIG:-training/sim_recovery_vit_lstm.toml}   # the shipped recipe (Table I)
UNTIL=${UNTIL:-1200}  # the last step of the schedule (a smaller number stops a chunk there; rerun to continue)
RUN=runs/$(basename "$CONFIG" .toml)

if [[ $step == collect || $step == all ]]; then
  # The scripted demonstrator; long objects with search (up to 3 runs per scene, the first success
  # kept, every run listed in the trial file). Failures are kept, tagged, and left out of training by
  # the dataset loader. Fewer bag and short-object scenes: a soft (FEM) trial costs ~5x a rigid one.
  L=data/sim_demo/long
  twin collect --out $L --objects corrugated_box --orientations 45 90 135 --seed-list $(seq 2000 2011) \
    --option attempts=3 --workers "$W"
  twin collect --out $L --objects pet_bottle_bag --orientations 45 90 --seed-list $(seq 2000 2005) \
    --option attempts=3 --workers "$W"
  twin collect --out $L --objects pet_bottle_bag --orientations 135 --seed-list $(seq 2000 2003) \
    --option attempts=3 --workers "$W"
  twin collect --out data/sim_demo/short --objects sponge stuffed_apple --orientations 90 \
    --seed-list $(seq 2000 2004) --workers "$W"
fi
if [[ $step == collect-recovery || $step == all ]]; then
  # Recovery demonstrations: the same demonstrator, its commands sent with a smooth 0.03 rad perturbation
  # (training/demo_recovery.toml); each file keeps the unperturbed command as the imitation target. Fewer
  # bag scenes, as above.
  R=data/sim_recovery
  C=(--demo-config training/demo_recovery.toml --workers "$W")
  twin collect --out $R/long --objects corrugated_box --orientations 45 90 135 --seed-list $(seq 2000 2039) \
    --option attempts=3 "${C[@]}"
  twin collect --out $R/short --objects stuffed_apple sponge --orientations 90 --seed-list $(seq 2000 2014) "${C[@]}"
  twin collect --out $R/long --objects pet_bottle_bag --orientations 45 90 135 --seed-list $(seq 2000 2007) \
    --option attempts=3 "${C[@]}"
fi
if [[ $step == collect-more ]]; then
  # A second recovery set on new scenes, for training/sim_all_vit_lstm.toml (the larger plan of
  # docs/results/policy.md): both demonstrator versions on the box, the current one on the others.
  R=data/more_recovery
  C=(--demo-config training/demo_recovery.toml --workers "$W")
  twin collect --out $R/long --objects corrugated_box --orientations 45 90 135 --seed-list $(seq 2040 2079) \
    --option attempts=3 "${C[@]}"
  twin collect --out $R/short --objects stuffed_apple sponge --orientations 90 --seed-list $(seq 2015 2029) "${C[@]}"
  twin collect --out data/more_first_recovery/long --objects corrugated_box --orientations 45 90 135 \
    --seed-list $(seq 2040 2079) --option attempts=3 --demo-config training/demo_first_recovery.toml --workers "$W"
  twin collect --out $R/long --objects pet_bottle_bag --orientations 45 90 135 --seed-list $(seq 2008 2015) \
    --option attempts=3 "${C[@]}"
fi
if [[ $step == collect-causal ]]; then
  # The box's 135° scenes of the default and recovery sets again, demonstrated causally
  # (training/demo_causal*.toml: the thumb waits for the touch), for training/sim_causal_vit_lstm.toml.
  C=(--option attempts=3 --orientations 135 --workers "$W")
  twin collect --out data/causal_demo/long --objects corrugated_box --seed-list $(seq 2000 2011) \
    --demo-config training/demo_causal.toml "${C[@]}"
  twin collect --out data/causal_recovery/long --objects corrugated_box --seed-list $(seq 2000 2039) \
    --demo-config training/demo_causal_recovery.toml "${C[@]}"
fi
if [[ $step == collect-dagger ]]; then
  # Labelled rollouts of the shipped policy (twin.control.dagger): the policy drives, alone (expert_share 0)
  # or blended half and half with the demonstrator, and the demonstrator's command at each tick is the
  # label. New training scenes; failures are kept (the labels are what matters), for
  # training/sim_dagger_vit_lstm.toml. LEARNER picks the policy to label and FIRST_SEED its scenes (a later
  # round: the fine-tuned policy on new seeds, e.g. LEARNER=runs/sim_dagger_vit_lstm/best.pt FIRST_SEED=2120).
  LEARNER=${LEARNER:-policies/vit_lstm_sim/policy.pt}
  S=${FIRST_SEED:-2100}
  D=data/dagger
  for b in 0 0.5; do
    C=(--controller dagger --option checkpoint="$LEARNER" --option expert_share=$b --workers "$W")
    twin collect --out $D/long --objects corrugated_box --orientations 45 90 135 --seed-list $(seq $S $((S + 19))) "${C[@]}"
    twin collect --out $D/long --objects pet_bottle_bag --orientations 45 90 135 --seed-list $(seq $S $((S + 3))) "${C[@]}"
    twin collect --out $D/short --objects sponge stuffed_apple --orientations 90 --seed-list $(seq $S $((S + 3))) "${C[@]}"
  done
fi
if [[ $step == collect-first || $step == all ]]; then
  # The box demonstrated by the demonstrator's first version (training/demo_first.toml), default and
  # recovery sets, same scenes: the training configs' box source (data/sim_*/long) reads these too.
  twin collect --out data/sim_first_demo/long --objects corrugated_box --orientations 45 90 135 \
    --seed-list $(seq 2000 2011) --option attempts=3 --demo-config training/demo_first.toml --workers "$W"
  twin collect --out data/sim_first_recovery/long --objects corrugated_box --orientations 45 90 135 \
    --seed-list $(seq 2000 2039) --option attempts=3 --demo-config training/demo_first_recovery.toml --workers "$W"
fi
train() {  # train CONFIG [UNTIL]: one run, resumed where it stopped (default: the whole schedule)
  local run=runs/$(basename "$1" .toml) opts=()
  [[ -f $run/last.pt ]] && opts=(--resume)
  [[ -n ${2:-} ]] && opts+=(--until "$2")
  twin train --config "$1" "${opts[@]}"
  twin analyze --curves "$run" --out "$run/report"
}
if [[ $step == train || $step == all ]]; then
  train "$CONFIG" "$UNTIL"
fi
if [[ $step == ablations || $step == all ]]; then
  train training/sim_recovery_lstm_only.toml
  train training/sim_recovery_vit_only.toml
fi
if [[ $step == longer ]]; then  # the shipped recipe on a 2400-step schedule
  run=runs/sim_recovery_vit_lstm_2400 opts=()
  [[ -f $run/last.pt ]] && opts=(--resume)
  twin train --config "$CONFIG" --steps 2400 --out "$run" "${opts[@]}"
fi
if [[ $step == closed-loop ]]; then  # 60 steps from the shipped policy with the run-time input mixing
  train training/sim_recovery_vit_lstm_closed_loop.toml
fi
if [[ $step == causal ]]; then  # the shipped recipe with the 135° demonstrations of collect-causal
  train training/sim_causal_vit_lstm.toml
fi
if [[ $step == dagger ]]; then  # the shipped policy fine-tuned on its labelled rollouts (collect-dagger)
  train training/sim_dagger_vit_lstm.toml
fi
if [[ $step == export || $step == all ]]; then
  twin export-policy "$RUN/best.pt" --out policies/vit_lstm_sim \
    --card data="data/sim_demo + data/sim_recovery (tools/policy_experiment.sh collect collect-recovery)" --card config="$CONFIG"
fi
if [[ $step == tables || $step == all ]]; then
  P=policies/vit_lstm_sim/policy.pt
  twin eval --table II --controller policy --checkpoint $P --first-seed "$REPORT_SEED" --workers "$W" --out runs/table2_vit_lstm
  for k in lstm_only vit_only; do
    twin eval --table II --controller policy --checkpoint runs/sim_recovery_$k/best.pt --first-seed "$REPORT_SEED" \
      --workers "$W" --out runs/table2_$k
  done
  twin eval --table II --controller demo --first-seed "$REPORT_SEED" --workers "$W" --out runs/table2_demo
  twin eval --table III --controller policy --checkpoint $P --first-seed "$REPORT_SEED" --workers "$W" --out runs/table3_vit_lstm
  twin eval --table IV --controller policy --checkpoint $P --first-seed "$REPORT_SEED" --workers "$W" --out runs/table4_vit_lstm
  twin eval --table IV --controller replay --replay-from data/sim_demo --first-seed "$REPORT_SEED" --workers "$W" --out runs/table4_replay
  twin eval --table V --controller policy --checkpoint $P --first-seed "$REPORT_SEED" --workers "$W" --out runs/table5_vit_lstm
  twin analyze --checkpoint $P data/sim_recovery/long --out runs/analysis_vit_lstm
fi
