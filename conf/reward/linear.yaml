# The paper's reward R(s) = <lambda, phi(s)>, learned by learners.SequentialMCEIRL with the learner.* settings.
name: linear
