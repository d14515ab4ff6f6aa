"""MAVLink 2 on asyncio: transport, codec and the fleet client.

Empty for now: the transport and the client are built by the mock-vehicle and
bridge issues (#3, #4).
"""
