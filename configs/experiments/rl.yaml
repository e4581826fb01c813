# Does what the RL actor learns reach the deployed planner? (issue 24) Run:
#   coirl experiments --plan configs/experiments/rl.yaml --out docs
# Every row gets the demo's size and budget (configs/experiments/demo_cpu.yaml) on the demo world,
# 3 seeds, and is then tested on a second world it never trained on (the demo preset with seed 1: open
# loop on all 56 scenes, coirl sim on its 14 validation scenes). Which world each choice read is
# recorded under `choices:` (the stage-2 rows were chosen reading the test world as well as
# validation); the report states it from that record.
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2]
common: [configs/experiments/demo_cpu.yaml]
test_world: {dataroot: data/synth-demo-test, seed: 1, split: all}
sim: {scenes: val, agents: log}
runs:
  # the IL baseline to beat: LAW, no mask
  - {name: LAW, config: configs/law.yaml}
  # the paper's settings (inverse masks, the release's score on the training batches, k = 100, 1 / 10)
  - {name: CoIRL-AD, config: configs/coirl.yaml}
  # the paper's competition scores and decides but never exchanges: CoIRL-AD w/o comp, instrumented
  - {name: observer, config: configs/coirl.yaml, args: [--competition.mode, observe]}
  # is the RL actor's early collision gain the reward's information? the collision term off
  - {name: observer no collision, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.reward.collision, "false"]}
  # the imitation reward on displacements (the release score's term) instead of positions
  - {name: observer displacement imitation, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.reward.imitation_on, displacement]}
  # part 2, each mechanism alone on the observer: sigma with a gradient at its floor
  - {name: observer sigma offset, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.sigma_bound, offset]}
  # a collision penalty that does not fade with the horizon
  - {name: observer collision penalty, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.reward.collision_mode, penalty]}
  # a critic that knows something: the world model also learns the RL actor's tokens, the critic
  # learns on imagined states
  - {name: observer trained critic, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.wm_on_rl, "true", --model.critic_on_imagined, "true"]}
  # the paper's group size G = 32 (the demo's is 8)
  - {name: observer G32, config: configs/coirl.yaml, args: [--competition.mode, observe, --model.group_size, "32"]}
  # the paper's competition exchanging the whole decision path (waypoint attention too)
  - {name: CoIRL-AD decision path, config: configs/coirl.yaml, args: [--competition.exchange, decision_path]}
  # the acting competition: position L2 on 3 held-out scenes (the demo), the whole decision path
  - {name: acting comp, config: configs/demo.yaml, args: [--competition.exchange, decision_path]}
  # the second-imitator control: an RL actor with no policy gradient and a strong BC term, the same
  # acting competition. It changes two things (the policy gradient off, beta 0.005 -> 1.0), so it is
  # marked confounded under `controls:`
  - {name: second imitator, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --model.pg_estimator, release, --model.beta, "1.0"]}
  # a score that can see what RL learns: the training reward on the held-out scenes
  - {name: reward-holdout comp, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --competition.score, reward]}
  # both actors with no mask (as LAW), the acting competition: against LAW directly
  - {name: no mask acting comp, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --causal_mask.il, none, --causal_mask.rl, none]}
  # stage 2, the combination of what helped (chosen from seeds 0-1 of the rows above, reading their
  # validation and test-world figures: `choices:`): both actors
  # unmasked, the acting competition exchanging the whole decision path, imitation on displacements
  # in the reward (the RL actor's L2 stays near the IL actor's) and the paper's G = 32
  - {name: combination, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --causal_mask.il, none, --causal_mask.rl, none,
            --model.reward.imitation_on, displacement, --model.group_size, "32"]}
  # its second-imitator control: the same, with an RL actor that has no policy gradient and a strong
  # BC term (two changes: confounded, `controls:`)
  - {name: combination imitator, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --causal_mask.il, none, --causal_mask.rl, none,
            --model.reward.imitation_on, displacement, --model.group_size, "32",
            --model.pg_estimator, release, --model.beta, "1.0"]}
sections: [caveats, verdicts, choices, goal, controls, open_loop_test_world, closed_loop_test_world, instruments,
           mechanisms, exchanges, claims, notes, planners, convergence, competition, baselines, training, plots]
goal:  # each row's deployed (IL) actor against LAW's, on the test world
  baseline: LAW
  rows: [CoIRL-AD, CoIRL-AD decision path, acting comp, second imitator, reward-holdout comp, no mask acting comp,
         combination, combination imitator]
  criteria:
    - {label: Col avg, value: test_world.il.Col_avg, want: lower}
    - {label: L2 avg, value: test_world.il.L2_avg, want: not higher}
    - {label: PDMS, value: sim.pdms, want: higher}
    - {label: at-fault collisions, value: sim.at_fault_collisions, want: lower}
    - {label: PDMS against constant velocity, value: sim.pdms, against: test_world_baselines.cv.pdms, want: higher}
controls:  # an acting competition against the same with an RL actor that only imitates
  values:
    - {label: test-world Col avg (IL), value: test_world.il.Col_avg}
    - {label: test-world L2 avg (IL), value: test_world.il.L2_avg}
    - {label: PDMS, value: sim.pdms}
  pairs:
    - row: acting comp
      control: second imitator
      confounded: &two_changes >-
        the control turns the policy gradient off (the release's pg_estimator, whose actor loss has no
        gradient) and also raises beta from 0.005 to 1.0, so it changes two things and cannot attribute a
        difference to the policy gradient. A control that changes one thing (policy gradient off, beta kept)
        is planned in the next RL plan (issue 31). It was not re-run here: every stored run predates the
        data-order change of issue 29, and a re-run would mix two training paths in one table.
    - {row: combination, control: combination imitator, confounded: *two_changes}
mechanisms:  # each mechanism alone on the observer, whose RL actor learns by itself
  against: observer
  rows: [observer no collision, observer displacement imitation, observer sigma offset, observer collision penalty,
         observer trained critic, observer G32]
  values:
    - {label: RL actor Col avg, value: test_world.rl.Col_avg}
    - {label: Col steps 5-6, value: test_world.rl.Col_steps56}
    - {label: L2 avg, value: test_world.rl.L2_avg}
choices:  # what was chosen while the plan ran, and what was read to choose it
  - chose: 'the stage-2 row "combination": both actors unmasked, the acting competition exchanging the whole
      decision path, displacement imitation in the reward, G = 32'
    rows: [combination, combination imitator]
    from: seeds 0-1 of the stage-1 rows (the mechanism rows among them), while they ran
    read: [validation, test_world]
    note: >-
      The test world's open-loop figures were read as well as validation. On validation alone (the
      training world) the same seeds favoured no mask with the acting competition (IL 1.630 against LAW
      1.703 m, Col 3.55 against 4.90 %) and displacement imitation (RL actor 1.925 against 2.680 m), not
      G = 32, which was kept as the paper's value. Seed 2 of every row was not seen when choosing. Its
      control, "combination imitator", was added after the combination's three seeds had run.
caveats:
  - Every figure in this document predates the data-order change of issue 29 (a sampler whose training
    order is a function of (seed, epoch)); a rerun of this plan on the current code trains on another
    order and will not give these figures.
claims:
  - {claim: CoIRL-AD beats LAW in-city, model: CoIRL-AD, baseline: LAW}
baselines:
  LAW: [CoIRL-AD, observer, CoIRL-AD decision path, acting comp, second imitator, reward-holdout comp,
        no mask acting comp, combination, combination imitator]
notes: |
  Machine and code. Every run: this project's 2-core Intel Xeon (KVM) machine of 2026-12-18, two
  to four runs at a time with --num_threads 1, training code bc4f3c6 (recorded by every run). The
  two stage-2 rows ran last with the same code (their own plan files, results merged by spec). The
  one later commit to the training path, 2129c12, changed only comments in three config files.

  Three seeds a row. The exact permutation test cannot give p below 0.1 for three seeds against
  three, so no comparison in this document is significant, before or after the correction (the
  Verdicts section). The differences below are measured directions, not findings.

  The goal is not met: no row meets every criterion against LAW (no mask) on the test world.
  - Open loop, "combination" (both actors unmasked, the acting competition exchanging the whole
    decision path, displacement imitation in the reward, G = 32) has the lowest Col avg of the
    deployed actors: 3.12 against LAW's 3.73 % (lower by 0.61; each of its three seeds is below
    each of LAW's, p = 0.100, the smallest this test gives), with L2 1.726 against 1.715 m.
    Most of the difference is at steps 1-2 (Col 1.56 against 2.34 %); at steps 3-4 and 5-6 it is
    4.69 against 4.98 % and 7.77 against 8.21 %. Its RL actor's Col is 2.83 %, and the
    competition copied the RL actor into the IL actor at 2-5 of 6 comparisons per run. This row
    was chosen reading the test world's open-loop figures (Choices), so its test-world figures
    are not a held-out measurement.
  - Closed loop fails for every row, LAW included. On the test world's 14 scenes every planner
    collides in 10-13 scenes (NC 0.10-0.29) and leaves the drivable area in 8-11 (DAC
    0.24-0.45); the expert replays at PDMS 0.738. PDMS lies between 0.025 and 0.101 for all
    rows, a scene or two of 14. The combination's PDMS (0.044) is lower than LAW's (0.101) by
    0.057 (p = 0.200). Constant velocity scores 0.000 here: every row's PDMS is above it, but
    with three seeds the sign-flip test cannot give p below 0.25, so that criterion decides
    nothing. A likely reason for the closed-loop failure, not tested here: the planner is trained
    only on logged states, and the RL actor's rewards are computed on one imagined step from
    those logged states, so no part of training sees the states a closed loop drifts into (off
    the lane centre, late, close to an agent). Closed-loop data (rollouts in coirl sim, or
    DAgger-style relabelling) would address that; a better open-loop reward would not.

  Is it RL's information? These runs cannot say. Both second-imitator controls change two
  things at once: the policy gradient off (the release's pg_estimator) and beta raised from
  0.005 to 1.0 (Controls). A difference between a row and its control therefore cannot be
  attributed to the policy gradient. The combination's deployed actor collides less than its
  control's (3.12 against 3.67 %, lower by 0.56, p = 0.200) at L2 1.726 against 1.686 m. The
  masked pair goes the same way (acting comp 3.53 against second imitator 3.90 %, p = 0.100)
  with 0.145 m more L2. None of these is significant. The controls exchanged into the IL actor
  at 3-5 of 6 comparisons per run too, so the exchanges alone do not separate a row from its
  control. A control that changes one thing (policy gradient off, beta kept) is planned in the
  next RL plan (issue 31). It was not re-run here: every stored run predates the data-order
  change of issue 29, and a re-run would put two training paths in one table.

  What each mechanism did (Each mechanism alone: against the observer, whose RL actor learns
  alone; test world; none significant):
  - sigma with a gradient at its floor (sigma_bound offset): the floor share goes from 0.18 to
    0 on every seed (p = 0.100); the RL actor's Col (3.65 against 3.85 %, p = 0.6) and L2
    (2.21 against 2.48 m, p = 1.0) show no effect these seeds can measure.
  - collision penalty that does not fade: the share of groups with a collision signal goes from
    0.115 to 0.148 (p = 0.2); the RL actor's Col is 3.73 against 3.85 % (p = 0.7), and at steps
    5-6 it is higher, 9.46 against 6.59 % (p = 0.100; the observer's RL actor is unstable there).
  - the collision term off: the RL actor's Col is 3.62 against the observer's 3.85 % (p = 0.5):
    no sign at this budget that the collision term sets the RL actor's collision level, though
    three seeds cannot show a small effect.
  - displacement imitation: the observer's RL actor drifts at steps 5-6 (L2 there 9.3 ± 7.9 m
    over the seeds); with displacements its L2 avg is 1.849 ± 0.031 against 2.484 ± 0.932 m,
    lower on every seed (p = 0.100). ADCGS then ranks samples as the return does (corr 1.000)
    and sigma sits on its floor more often (0.33 against 0.18).
  - a critic that knows something (wm_on_rl + critic_on_imagined): the world model's error on
    the RL actor's tokens falls from 1.38 to 0.24 (to the IL tokens' level; p = 0.100), yet
    gamma V_ref(s') still varies within a group by 0.3 % of the return's std (0.003 against
    0.005, p = 0.5). The group z-score removes V(s), and V_ref(s') carries almost nothing beyond
    the return: these runs measure no effect of the dreaming critic, in the paper's design or
    with this fix.
  - G = 32: the share of groups with a collision signal goes from 0.115 to 0.215 (at steps 5-6
    from 0.115 to 0.274; p = 0.100 each), the RL actor's Col is 3.69 against 3.85 % (p = 0.8);
    it costs about 40 % more time per run (the runs' minutes are in results.json).
  - the paper's competition (release score on the training batches) never exchanged into the IL
    actor in any of its 6 runs (CoIRL-AD, CoIRL-AD decision path); exchanging the decision path
    removes the splice (the RL actor's L2 at the end is then within 0.02 m of the IL actor's),
    but the IL actor still wins every decision. The reward-holdout score exchanged at 1-4 of 6;
    its deployed actor's Col (3.90 %) and L2 (1.840 m) are both above LAW's.

  How the stage-2 rows were chosen: the Choices section (the plan's `choices`).

  Consequences. No configs/coirl_plus.yaml: the goal is not met, and the demo keeps
  configs/demo.yaml. The combination is one row of this plan for whoever wants to push on it;
  it needs a held-out world it was not chosen on, more seeds, and a control that changes one thing.
