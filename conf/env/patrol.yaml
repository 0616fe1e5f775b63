# The paper's patrol task (Section V): every default is in safe_marl/envs/config.py (PatrolConfig).
{}
