"""RetoVLA served through LeRobot 0.7's remote inference (Zenoh, MessagePack envelopes), with what it lacks.

server.py    `retovla serve`: LeRobot's PolicyServer/SessionWorker, one session slot per robot
screen.py    a clear refusal for what LeRobot's codec refuses (pickles included), where its server is silent
security.py  the token and TLS as Zenoh configuration; no bind off loopback without the token
contract.py  the features a deployment declares, read from the checkpoint
client.py    `retovla robot-client`: LeRobot's lerobot-rollout --inference.type=remote with the token and TLS
load.py      the load test: robots on LeRobot's RemoteClient, droppers, nothing lost or misrouted
cli.py       the two subcommands' parsers
"""
