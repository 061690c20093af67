"""Two-stage quadrotor fine-tuning of the generator (paper, "Model Adaptation for Quadrotor Deployment").

``data`` (stage-1 problems from sampled flat outputs), ``penalties`` (torch quadrotor terms and the
anchor), ``stage1`` (the shared fine-tuning loop and stage 1), ``stage2`` (feasibility terms in the
augmented Lagrangian), ``evaluate`` (pretrained vs stage 1 vs stage 2: problems and flights),
``cli`` (``se3gym finetune stage1|stage2|eval``).
"""
