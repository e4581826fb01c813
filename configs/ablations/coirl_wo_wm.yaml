# base: ../coirl.yaml
# Main table: CoIRL-AD w/o wm: no imagination, no critic (naive PGGS, the paper's eq. of section
# 3.3), in the release's form of that path (loss_rl_group_sampling): step-aware group i sums the
# rewards and log pi of steps t <= i, the imitation reward is on displacements, and the n groups'
# losses are summed. The paper's form: --model.pggs_form paper --model.reward.imitation_on position.
model:
  rl_method: pggs
  pggs_form: release
  reward:
    imitation_on: displacement
