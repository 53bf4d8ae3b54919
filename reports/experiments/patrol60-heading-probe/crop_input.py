import json, numpy as np
from PIL import Image
import os
root=os.environ.get('DATA', '.cache/datasets/patrol') + '/episodes'
H={'north':0,'south':1,'east':2,'west':3}
sw,sh,dw,dh=160,96,100,60
xs=np.minimum((2*np.arange(dw)+1)*sw//(2*dw),sw-1); ys=np.minimum((2*np.arange(dh)+1)*sh//(2*dh),sh-1)
rows={'cam1':[], 'cam2':[]}
for e in range(5):
    ep=f'{root}/ep{e:06d}'
    for line in open(f'{ep}/labels.jsonl'):
        d=json.loads(line)
        ex={x['name']:x for x in d['experts']}
        for cam,c in d['cameras'].items():
            for b in c.get('boxes',[]):
                if b['visible_fraction']<0.6: continue
                img=np.asarray(Image.open(f"{ep}/{cam}/rgb/{c['frame']:06d}.png").convert('RGB'),dtype=np.uint8)
                small=img[ys][:,xs]
                kx=(xs>=b['x0'])&(xs<=b['x1']); ky=(ys>=b['y0'])&(ys<=b['y1'])
                if kx.sum()<2 or ky.sum()<2: continue
                crop=small[ky][:,kx]
                f=np.asarray(Image.fromarray(crop).resize((12,8),Image.NEAREST),dtype=np.float32)/255
                rows[cam].append((e, H[ex[b['id']]['state']['heading']], f.ravel(), kx.sum(), ky.sum()))
def logreg(X,y,Xt,k=4,it=300,lr=0.5,l2=1e-3):
    mu=X.mean(0); sd=X.std(0)+1e-6; X=(X-mu)/sd; Xt=(Xt-mu)/sd
    W=np.zeros((X.shape[1],k)); b=np.zeros(k); Y=np.eye(k)[y]
    for _ in range(it):
        z=X@W+b; z-=z.max(1,keepdims=True); p=np.exp(z); p/=p.sum(1,keepdims=True)
        g=p-Y; W-=lr*(X.T@g/len(X)+l2*W); b-=lr*g.mean(0)
    return (Xt@W+b).argmax(1)
for cam,r in rows.items():
    e=np.array([x[0] for x in r]); y=np.array([x[1] for x in r]); X=np.stack([x[2] for x in r])
    tr=e<4; te=e==4
    pred=logreg(X[tr],y[tr],X[te])
    w=np.array([x[3] for x in r]); h=np.array([x[4] for x in r])
    print(cam,'boxes',len(r),'test',te.sum(),'heading acc on the 100x60 input crop',(pred==y[te]).mean().round(3),'box px w %.1f h %.1f (median %d x %d)'%(w.mean(),h.mean(),np.median(w),np.median(h)))
